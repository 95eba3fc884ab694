"""A control step's batches of solves spread over the model workers on the bus.

:class:`WorkerPool` is a row solver (:class:`ctr_common.model.kinematics.RowSolver`): the
controller's steering (the control layer's ``steering.Steering``, which this module does not
import) hands it the batches of one step (rows to solve for their tips, or for their tips
with J and C), and it sends each live model worker (found by its liveliness token
``alive/model_worker/<name>``) a share as a ``model/<name>/solve`` query. A share whose
worker dies or times out is re-sent to another worker, and solved here as a last resort; a
batch too small to be worth a round trip is solved here at once. docs/architecture.md, "Model
workers".
"""

from __future__ import annotations

import logging
import os
import threading
import time
import uuid

import numpy as np
import zenoh

from ctr_common.model.mechanics import Guess, Model
from ctr_common.runtime.buffers import FloatRing
from ctr_common.runtime.bus import live_names
from ctr_common.runtime.keys import Keys
from ctr_common.runtime.messages import MessageError, SolveReply, SolveRequest, decode, encode

__all__ = ["ROW_COST", "WorkerPool"]

#: what one row costs a solver, in rows solved for their tip: a row with its sensitivities is
#: one more integration with 14 tangent rows (docs/benchmarks.md, "Worker pool")
ROW_COST: dict[str, int] = {"tips": 1, "sensitivities": 8}

#: shares' timings kept for :meth:`WorkerPool.summary` (the latest ones; a few minutes of steps)
TRACE_ROWS = 10000

#: cores the controller leaves to others before it takes a share itself: its own main loop and
#: one more process (on a machine with no more cores, its share only adds contention:
#: docs/benchmarks.md, "Worker pool")
OWN_SHARE_SPARE_CORES = 2


class WorkerPool:
    """Row solver over the live model workers (found by their liveliness tokens)."""

    def __init__(self, session: zenoh.Session, keys: Keys, model: Model, log: logging.Logger,
                 timeout_s: float, max_workers: int = 0, min_remote_rows: int = 256):
        self.session, self.keys, self.log = session, keys, log
        self.model = model
        self.timeout_s = timeout_s
        self.max_workers = max_workers
        self.prefix = keys.workers_alive
        self.alive: set[str] = set(live_names(session, self.prefix))
        self.lock = threading.Lock()
        self.resent = 0
        self.local = 0
        # below this many tip rows' worth of work a round trip costs more than the solves
        self.min_rows_remote = min_remote_rows
        # (to worker, compute, back) ms of the latest shares
        self.trace = FloatRing(TRACE_ROWS, 3)
        self.own_share = (os.cpu_count() or 1) > len(self.alive) + OWN_SHARE_SPARE_CORES
        self._sub = session.liveliness().declare_subscriber(
            self.prefix + "/**", self._on_token, history=True)

    def _on_token(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr)[len(self.prefix) + 1:]
        with self.lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self.alive.add(name)
            else:
                self.alive.discard(name)
                self.log.warning("model worker %s is gone", name)

    def workers(self) -> list[str]:
        with self.lock:
            names = sorted(self.alive)
        return names[: self.max_workers] if self.max_workers > 0 else names

    def _send(self, worker: str, req: SolveRequest):
        req.stamp = time.time()
        return self.session.get(self.keys.solve(worker), payload=encode(req),
                                    timeout=self.timeout_s, target=zenoh.QueryTarget.ALL,
                                    consolidation=zenoh.ConsolidationMode.NONE)

    @staticmethod
    def _collect(handler, expect_rows: int, rid: str, sens: bool) -> SolveReply | None:
        """The first valid reply to request ``rid`` with the rows (and, for ``sens``, their
        sensitivities) asked for; None if none comes in time."""
        for reply in handler:
            if reply.ok is None:
                continue
            try:
                rep = decode(reply.ok.payload.to_bytes(), SolveReply)
            except MessageError:
                continue
            if (rep.request_id == rid and rep.tips.shape[0] == expect_rows
                    and (not sens or rep.J.shape[0] == expect_rows)):
                return rep
        return None

    def solve_tips(self, Q, F, guess: Guess, *, grid=None, starts=None):
        """Tips of the rows (as :meth:`Model.solve_tips`), spread over the workers."""
        tips, _, _, ok, Z = self._spread("tips", Q, F, guess, grid, starts)
        return tips, ok, Z

    def solve_sensitivities(self, Q, F, guess: Guess, *, grid=None, starts=None):
        """Tips, J and C of the rows (as :meth:`Model.solve_sensitivities`), spread over the
        workers."""
        return self._spread("sensitivities", Q, F, guess, grid, starts)

    def _local(self, want: str, Q, F, guess: Guess, grid, starts):
        """(tips, J, C, ok, Z) of rows solved in this process (J, C None for tips)."""
        if want == "sensitivities":
            return self.model.solve_sensitivities(Q, F, guess, grid=grid, starts=starts)
        tips, ok, Z = self.model.solve_tips(Q, F, guess, grid=grid, starts=starts)
        return tips, None, None, ok, Z

    def _spread(self, want: str, Q, F, guess: Guess, grid, starts):
        """Solve the rows: small batches here; large ones in shares, one for this process
        (computed while the workers compute theirs) and one per live worker. Returns
        (tips, J, C, ok, Z), J and C None for tips."""
        n_rows = Q.shape[0]
        names = self.workers()
        if not names or n_rows * ROW_COST[want] < self.min_rows_remote:
            return self._local(want, Q, F, guess, grid, starts)
        m = self.model.n
        sens = want == "sensitivities"
        tips = np.full((n_rows, 3), np.nan)
        ok = np.zeros(n_rows, dtype=bool)
        Z = np.full((n_rows, m + 2), np.nan)
        J = np.full((n_rows, 3, 2 * m), np.nan) if sens else None
        C = np.full((n_rows, 3, 3), np.nan) if sens else None

        def put(rows, part) -> None:
            tips[rows], ok[rows], Z[rows] = part[0], part[3], part[4]
            if sens:
                J[rows], C[rows] = part[1], part[2]

        guess = self.model.chord_guess(guess, grid)  # once here, not in every worker
        B = guess.B if guess.B is not None else np.zeros((0, 0))
        # with spare cores the controller takes a share too (OWN_SHARE_SPARE_CORES)
        own = 1 if self.own_share else 0
        parts = np.array_split(np.arange(n_rows), len(names) + own)
        mine = parts[0] if own else np.zeros(0, dtype=np.int64)
        shares = parts[own:]
        pending = []
        for worker, rows in zip(names, shares, strict=True):
            if rows.size == 0:
                continue
            rid = uuid.uuid4().hex
            req = SolveRequest(Q=Q[rows], F=F[rows], z=guess.z, guess_q=guess.q,
                               guess_force=guess.force, B=B,
                               grid=np.asarray(grid if grid is not None else [], dtype=np.int64),
                               starts=starts[rows] if starts is not None else np.zeros((0, 0)),
                               request_id=rid, want=want)
            pending.append((worker, rows, req, self._send(worker, req)))
        if mine.size:
            put(mine, self._local(want, Q[mine], F[mine], guess, grid,
                                  None if starts is None else starts[mine]))
        for worker, rows, req, handler in pending:
            rep = self._collect(handler, rows.size, req.request_id, sens)
            if rep is not None:
                now = time.time()
                self.trace.append(1e3 * (rep.stamp - rep.compute_ms / 1e3 - req.stamp),
                                  rep.compute_ms, 1e3 * (now - rep.stamp))
            if rep is None:
                rep = self._resend(worker, rows, req, sens)
            if rep is None:
                self.local += 1
                put(rows, self._local(want, Q[rows], F[rows], guess, grid,
                                      None if starts is None else starts[rows]))
                continue
            put(rows, (rep.tips, rep.J, rep.C, rep.ok, rep.Z))
        return tips, J, C, ok, Z

    def _resend(self, failed: str, rows, req: SolveRequest, sens: bool) -> SolveReply | None:
        self.log.warning("model worker %s did not answer its %d rows: re-sending",
                             failed, rows.size)
        with self.lock:
            self.alive.discard(failed)
        for other in self.workers():
            self.resent += 1
            rep = self._collect(self._send(other, req), rows.size, req.request_id, sens)
            if rep is not None:
                return rep
        return None

    def summary(self) -> str:
        """The shares' timing (median / p99 ms) for the log."""
        if not len(self.trace):
            return "no shares sent to workers"
        tr = self.trace.values()
        p50, p99 = np.percentile(tr, 50, axis=0), np.percentile(tr, 99, axis=0)
        return (f"worker shares (ms, median / p99): to worker {p50[0]:.2f} / {p99[0]:.2f}, "
                f"compute {p50[1]:.2f} / {p99[1]:.2f}, back {p50[2]:.2f} / {p99[2]:.2f}")

    def close(self) -> None:
        """Stop following the workers' liveliness."""
        self._sub.undeclare()
