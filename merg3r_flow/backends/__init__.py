"""Geometry backends of ``infer-subset``: one registry and one contract (``base.py``)."""
