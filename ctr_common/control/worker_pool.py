"""A control step's perturbed solves spread over the model workers on the bus.

:class:`WorkerPool` is a row solver (:data:`ctr_common.model.kinematics.RowSolver`): the
controller's :class:`~ctr_common.control.steering.Steering` hands it the batch of perturbed
configurations of one step, and it sends each live model worker (found by its liveliness
token ``alive/model_worker/<name>``) a share as a ``model/<name>/solve`` query. A share whose
worker dies or times out is re-sent to another worker, and solved here as a last resort; a
batch too small to be worth a round trip is solved here at once. docs/architecture.md,
"Model workers".
"""

from __future__ import annotations

import logging
import os
import threading
import time
import uuid
from collections import deque

import numpy as np
import zenoh

from ctr_common.model.mechanics import Guess, Model
from ctr_common.runtime.bus import live_names
from ctr_common.runtime.keys import Keys
from ctr_common.runtime.messages import MessageError, SolveReply, SolveRequest, decode, encode

__all__ = ["WorkerPool"]


class WorkerPool:
    """Row solver over the live model workers (found by their liveliness tokens)."""

    def __init__(self, session: zenoh.Session, keys: Keys, model: Model, log: logging.Logger,
                 timeout_s: float, max_workers: int = 0):
        self.session, self.keys, self.log = session, keys, log
        self.model = model
        self.timeout_s = timeout_s
        self.max_workers = max_workers
        self.prefix = keys.workers_alive
        self.alive: set[str] = set(live_names(session, self.prefix))
        self.lock = threading.Lock()
        self.resent = 0
        self.local = 0
        self.min_rows_remote = 32  # below this a round trip costs more than the solves
        # (to worker, compute, back) ms of the latest shares
        self.trace: deque[tuple[float, float, float]] = deque(maxlen=10000)
        self.own_share = (os.cpu_count() or 1) > len(self.alive) + 2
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
    def _collect(handler, expect_rows: int, rid: str) -> SolveReply | None:
        for reply in handler:
            if reply.ok is None:
                continue
            try:
                rep = decode(reply.ok.payload.to_bytes(), SolveReply)
            except MessageError:
                continue
            if rep.request_id == rid and rep.tips.shape[0] == expect_rows:
                return rep
        return None

    def __call__(self, Q, F, guess: Guess, grid, starts):
        """Solve the rows: small batches here; large ones in shares, one for this process
        (computed while the workers compute theirs) and one per live worker."""
        n_rows = Q.shape[0]
        names = self.workers()
        tips = np.full((n_rows, 3), np.nan)
        ok = np.zeros(n_rows, dtype=bool)
        Z = np.full((n_rows, self.model.n + 2), np.nan)
        if not names or n_rows < self.min_rows_remote:
            return self.model.solve_tips(Q, F, guess, grid=grid, starts=starts)
        B = guess.B if guess.B is not None else np.zeros((0, 0))
        # with spare cores the controller takes a share too (on two cores it only adds
        # contention: measured 91 % of 50 ms deadlines with, 97.5 % without)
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
                               request_id=rid)
            pending.append((worker, rows, req, self._send(worker, req)))
        if mine.size:
            t, o, z = self.model.solve_tips(Q[mine], F[mine], guess, grid=grid,
                                            starts=None if starts is None else starts[mine])
            tips[mine], ok[mine], Z[mine] = t, o, z
        for worker, rows, req, handler in pending:
            rep = self._collect(handler, rows.size, req.request_id)
            if rep is not None:
                now = time.time()
                self.trace.append((1e3 * (rep.stamp - rep.compute_ms / 1e3 - req.stamp),
                                   rep.compute_ms, 1e3 * (now - rep.stamp)))
            if rep is None:
                rep = self._resend(worker, rows, req)
            if rep is None:
                self.local += 1
                t, o, z = self.model.solve_tips(Q[rows], F[rows], guess, grid=grid,
                                                starts=None if starts is None else starts[rows])
                tips[rows], ok[rows], Z[rows] = t, o, z
                continue
            tips[rows], ok[rows], Z[rows] = rep.tips, rep.ok, rep.Z
        return tips, ok, Z

    def _resend(self, failed: str, rows, req: SolveRequest) -> SolveReply | None:
        self.log.warning("model worker %s did not answer its %d rows: re-sending",
                             failed, rows.size)
        with self.lock:
            self.alive.discard(failed)
        for other in self.workers():
            self.resent += 1
            rep = self._collect(self._send(other, req), rows.size, req.request_id)
            if rep is not None:
                return rep
        return None

    def summary(self) -> str:
        """The shares' timing (median / p99 ms) for the log."""
        if not self.trace:
            return "no shares sent to workers"
        tr = np.array(self.trace)
        p50, p99 = np.percentile(tr, 50, axis=0), np.percentile(tr, 99, axis=0)
        return (f"worker shares (ms, median / p99): to worker {p50[0]:.2f} / {p99[0]:.2f}, "
                f"compute {p50[1]:.2f} / {p99[1]:.2f}, back {p50[2]:.2f} / {p99[2]:.2f}")

    def close(self) -> None:
        """Stop following the workers' liveliness."""
        self._sub.undeclare()
