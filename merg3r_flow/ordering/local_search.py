"""Local search for the maximum-weight Hamiltonian path: 2-opt and Or-opt with neighbour lists.

The open path over N images is turned into a cycle over N + 1 nodes by a dummy node (index N)
whose similarity to every image is 0; the best cycle through the dummy, cut at the dummy, is the
best path. Moves:

- 2-opt: remove two cycle edges, reconnect the four ends the other way (a segment is reversed).
  Candidates: for image a and each neighbour c of a (its top-k list, plus the dummy), the move
  that creates edge (a, c); pruned as soon as w(a, c) <= w(a, succ a) (neighbours are sorted).
- Or-opt: move a segment of 1 to 3 consecutive nodes starting or ending at a next to a
  neighbour c of a, in either orientation (done as two or three 2-opt moves).

A queue of "dirty" images (don't-look bits) drives the search: an image leaves the queue when no
improving move starts from it, and the ends of every changed edge re-enter it. The search stops
when the queue is empty or after ``max_improvements`` moves (or ``time_limit_s``, which makes the
result timing-dependent). Every applied move strictly increases the weight, so it terminates.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Callable

import numpy as np

from merg3r_flow.ordering.oracle import Similarity
from merg3r_flow.ordering.similarity import TopKGraph

_EPS = 1e-9


class _Cycle:
    """A cycle as an array ``t`` (position -> node) and ``pos`` (node -> position), with the
    similarities of every node to its successor (``ws``) and predecessor (``wp``)."""

    def __init__(self, order: list[int], w: Callable[[int, int], float]) -> None:
        self.t = list(order)
        self.m = len(order)
        self.pos = [0] * self.m
        for p, v in enumerate(self.t):
            self.pos[v] = p
        self.w = w
        self.ws = [0.0] * self.m
        self.wp = [0.0] * self.m
        for p, v in enumerate(self.t):
            nxt = self.t[(p + 1) % self.m]
            wt = w(v, nxt)
            self.ws[v] = wt
            self.wp[nxt] = wt

    def succ(self, v: int) -> int:
        return self.t[(self.pos[v] + 1) % self.m]

    def pred(self, v: int) -> int:
        return self.t[(self.pos[v] - 1) % self.m]

    def _reverse(self, i: int, j: int) -> None:
        """Reverse the forward cyclic run of positions i..j (inclusive)."""
        m, t, pos, ws, wp = self.m, self.t, self.pos, self.ws, self.wp
        length = (j - i) % m + 1
        for s in range(length):
            v = t[(i + s) % m]
            ws[v], wp[v] = wp[v], ws[v]
        for s in range(length // 2):
            a, b = (i + s) % m, (j - s) % m
            va, vb = t[a], t[b]
            t[a], t[b] = vb, va
            pos[vb], pos[va] = a, b

    def two_opt(self, u1: int, v1: int, u2: int, v2: int, w12: float, wv: float) -> None:
        """Replace edges {u1, v1}, {u2, v2} by {u1, u2} (weight w12), {v1, v2} (weight wv).

        Requires v1 = succ(u1) and v2 = succ(u2), or v1 = pred(u1) and v2 = pred(u2).
        """
        if self.succ(u1) != v1:  # mirrored description: walk it the other way
            u1, v1, u2, v2, w12, wv = v1, u1, v2, u2, wv, w12
        # Forward: u1 -> v1 ... u2 -> v2. Reverse v1..u2 or, if shorter, v2..u1.
        m = self.m
        len_in = (self.pos[u2] - self.pos[v1]) % m + 1
        if len_in <= m - len_in:
            self._reverse(self.pos[v1], self.pos[u2])
        else:
            self._reverse(self.pos[v2], self.pos[u1])
        for a, b, wt in ((u1, u2, w12), (v1, v2, wv)):
            if self.succ(a) == b:
                self.ws[a], self.wp[b] = wt, wt
            else:
                self.wp[a], self.ws[b] = wt, wt

    def or_opt(self, x: int, s1: int, sl: int, y: int, c: int, d: int, reverse: bool) -> None:
        """Move the run s1..sl (x before it, y after it) into edge (c, d).

        Ends as c, s1..sl, d (``reverse`` False) or c, sl..s1, d (``reverse`` True).
        """
        w = self.w
        if c == y:
            self.two_opt(x, s1, y, d, w(x, y), w(s1, d))
        elif d == x:
            self.two_opt(c, x, sl, y, w(c, sl), w(x, y))
        else:
            self.two_opt(x, s1, c, d, w(x, c), w(s1, d))
            self.two_opt(x, c, y, sl, w(x, y), w(c, sl))
        if not reverse and s1 != sl:
            self.two_opt(c, sl, s1, d, w(c, s1), w(sl, d))


def local_search(
    path: np.ndarray,
    sim: Similarity,
    graph: TopKGraph,
    max_improvements: int = 1_000_000,
    time_limit_s: float | None = None,
    or_opt: bool = True,
) -> tuple[np.ndarray, int]:
    """Improve a Hamiltonian path by 2-opt and Or-opt moves.

    Args:
        path: [N] image indices in path order (a permutation of 0..N-1).
        sim: pairwise similarities.
        graph: candidate neighbours (top-k lists).
        max_improvements: stop after this many improving moves.
        time_limit_s: optional wall-clock limit (makes the result timing-dependent).
        or_opt: also try Or-opt moves.

    Returns:
        (improved [N] path, number of improving moves applied).
    """
    n = sim.n
    if n < 3:
        return np.asarray(path, np.int64).copy(), 0
    dummy = n
    pair = sim.pair

    def w(i: int, j: int) -> float:
        if i == dummy or j == dummy:
            return 0.0
        return pair(i, j)

    cyc = _Cycle([dummy, *np.asarray(path).tolist()], w)
    nbr_idx = graph.indices.tolist()
    nbr_w = graph.scores.astype(np.float64).tolist()
    nbrs: list[list[tuple[float, int]]] = []
    for a in range(n):
        lst = [(wt, c) for wt, c in zip(nbr_w[a], nbr_idx[a], strict=False) if c != a]
        lst.append((0.0, dummy))
        lst.sort(key=lambda e: -e[0])
        nbrs.append(lst)

    queue: deque[int] = deque(range(n))
    queued = [True] * n + [False]
    moves = 0
    deadline = None if time_limit_s is None else time.monotonic() + time_limit_s

    def push(*nodes: int) -> None:
        for v in nodes:
            if v != dummy and not queued[v]:
                queued[v] = True
                queue.append(v)

    def try_two_opt(a: int) -> bool:
        succ, pred, ws, wp = cyc.succ, cyc.pred, cyc.ws, cyc.wp
        # successor side: new edges (a, c), (succ a, succ c)
        b = succ(a)
        g1 = ws[a]
        for wac, c in nbrs[a]:
            if wac <= g1 + _EPS:
                break
            d = succ(c)
            if c == b or d == a:
                continue
            gain = wac + w(b, d) - g1 - ws[c]
            if gain > _EPS:
                cyc.two_opt(a, b, c, d, wac, w(b, d))
                push(a, b, c, d)
                return True
        # predecessor side: new edges (a, c), (pred a, pred c)
        b = pred(a)
        g1 = wp[a]
        for wac, c in nbrs[a]:
            if wac <= g1 + _EPS:
                break
            d = pred(c)
            if c == b or d == a:
                continue
            gain = wac + w(b, d) - g1 - wp[c]
            if gain > _EPS:
                cyc.two_opt(a, b, c, d, wac, w(b, d))
                push(a, b, c, d)
                return True
        return False

    def try_or_opt(a: int, forward: bool) -> bool:
        # In the "forward" frame succ/ws are the cycle's; otherwise the mirrored ones.
        if forward:
            succ, pred, ws, wp = cyc.succ, cyc.pred, cyc.ws, cyc.wp
        else:
            succ, pred, ws, wp = cyc.pred, cyc.succ, cyc.wp, cyc.ws
        x = pred(a)
        g_xa = wp[a]
        seg = [a]
        for _ in range(3):
            sl = seg[-1]
            y = succ(sl)
            if y == x or len(seg) + 3 > cyc.m:
                break
            w_xy = w(x, y)
            base = w_xy - g_xa - ws[sl]
            for wac, c in nbrs[a]:
                if wac <= g_xa + _EPS:
                    break
                if c in seg:
                    continue
                # A: c, a..sl, d  (a right after c)
                d = succ(c)
                if d not in seg:
                    gain = base + wac + w(sl, d) - ws[c]
                    if gain > _EPS:
                        cyc.or_opt(x, a, sl, y, c, d, reverse=False)
                        push(x, y, c, d, a, sl)
                        return True
                # B: e, sl..a, c  (a right before c)
                e = pred(c)
                if e not in seg:
                    gain = base + wac + w(e, sl) - wp[c]
                    if gain > _EPS:
                        cyc.or_opt(x, a, sl, y, e, c, reverse=True)
                        push(x, y, c, e, a, sl)
                        return True
            nxt = succ(sl)
            if nxt in (dummy, x):
                break
            seg.append(nxt)
        return False

    while queue:
        if moves >= max_improvements:
            break
        if deadline is not None and time.monotonic() > deadline:
            break
        a = queue.popleft()
        queued[a] = False
        improved = try_two_opt(a)
        if not improved and or_opt:
            improved = try_or_opt(a, True) or try_or_opt(a, False)
        if improved:
            moves += 1
            push(a)

    t = cyc.t
    start = cyc.pos[dummy]
    out = [t[(start + 1 + s) % cyc.m] for s in range(n)]
    return np.asarray(out, np.int64), moves
