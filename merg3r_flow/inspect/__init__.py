"""Looking at a workspace: ``merg3r inspect`` (tables / JSON), ``report`` (HTML), ``view`` (3D).

- :mod:`merg3r_flow.inspect.artifacts`: the schema, size, shapes, dtypes and value ranges of
  each artifact a stage declares (``StageSpec.outputs``; read and validated through
  :mod:`merg3r_flow.store`).
- :mod:`merg3r_flow.inspect.summaries`: stage-specific summaries (pure functions -> dicts).
- :mod:`merg3r_flow.inspect.collect`: the whole inspection document of a workspace.
- :mod:`merg3r_flow.inspect.plots` / :mod:`merg3r_flow.inspect.report`: the HTML report.
- :mod:`merg3r_flow.inspect.viewer`: the self-contained WebGL viewer page.
"""
