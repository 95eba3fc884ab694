"""A model worker: answers batched solve queries on its own key, announced by a liveliness
token (``ctr/<robot>/alive/model_worker/<name>``), so that the controller can spread the
perturbed solves of one control step over the machine's cores (or several machines).
"""

from __future__ import annotations

import queue
import sys
import time

import numpy as np

from ctr_common.model.mechanics import Guess, Model
from ctr_common.runtime.messages import MessageError, SolveReply, SolveRequest, decode, encode
from ctr_common.runtime.service import Context, ServiceSpec, main

#: announced where worker pools look for workers (alive/<run>/model_worker/<name>)
SERVICE = ServiceSpec("model_worker", worker=True)

#: s: how long the loop waits for a query before it looks at the stop event again
QUERY_WAIT_S = 0.1
#: ms: a batch that takes longer is logged (a share is worth sending only when it is fast
#: against a control period)
SLOW_BATCH_MS = 20.0


def solve(model: Model, req: SolveRequest, worker: str) -> SolveReply:
    """Solve a request's rows: their tips (``want = "tips"``), or their tips with J and C
    (``"sensitivities"``). A request the model refuses gives rows flagged not ok."""
    t0 = time.perf_counter()
    n = model.n
    b = req.Q.shape[0]
    B = req.B if req.B.size else None
    guess = Guess(z=req.z, q=req.guess_q, force=req.guess_force, tip=np.zeros(3), B=B)
    starts = req.starts if req.starts.size else None
    grid = req.grid if req.grid.size else None
    J, C = np.zeros((0, 3, 2 * n)), np.zeros((0, 3, 3))
    try:
        if req.want == "sensitivities":
            tips, J, C, ok, Z = model.solve_sensitivities(req.Q, req.F, guess, grid=grid,
                                                          starts=starts)
        else:
            tips, ok, Z = model.solve_tips(req.Q, req.F, guess, grid=grid, starts=starts)
    except ValueError:
        tips, ok, Z = np.full((b, 3), np.nan), np.zeros(b, bool), np.full((b, n + 2), np.nan)
        if req.want == "sensitivities":
            J, C = np.full((b, 3, 2 * n), np.nan), np.full((b, 3, 3), np.nan)
    return SolveReply(tips=tips, ok=ok, Z=Z, J=J, C=C, request_id=req.request_id,
                      worker=worker, compute_ms=1e3 * (time.perf_counter() - t0))


#: tip forces (N) of the warm-up rows: one unloaded, one loaded (the loaded formulation has
#: its own kernels)
WARM_FORCES = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1e-3]])


def warm(model: Model, q0: np.ndarray) -> None:
    """Load every compiled kernel a query can ask for, before the worker is announced: a
    worker's first batch would otherwise load them while a control step waits for its share.

    Parameters
    ----------
    model : Model
        The worker's model.
    q0 : numpy.ndarray
        A configuration the model solves, [beta (m), alpha (rad)].
    """
    sol = model.solve(q0)
    Q = np.repeat(np.asarray(q0, float)[None, :], len(WARM_FORCES), axis=0)
    model.solve_tips(Q, WARM_FORCES, sol.guess)
    model.solve_sensitivities(Q, WARM_FORCES, sol.guess)


def run(ctx: Context) -> int:
    model = Model(ctx.robot)
    warm(model, ctx.q0)
    key = ctx.keys.solve(ctx.name)
    pending: queue.Queue = queue.Queue()
    # the callback only queues the query; it is answered (and finalised) in this thread
    queryable = ctx.session.declare_queryable(key, pending.put)
    ctx.ready()
    served = 0
    while not ctx.stop.is_set():
        try:
            query = pending.get(timeout=QUERY_WAIT_S)
        except queue.Empty:
            continue
        with query:
            payload = query.payload
            try:
                req = decode(payload.to_bytes() if payload is not None else b"", SolveRequest)
            except MessageError as exc:
                ctx.reject(f"{key}: rejected: {exc}")
                query.reply_err(f"rejected: {exc}".encode())
                continue
            rep = solve(model, req, ctx.name)
            rep.stamp = time.time()
            if rep.compute_ms > SLOW_BATCH_MS:
                ctx.log.warning("slow batch: %d rows in %.1f ms", req.Q.shape[0], rep.compute_ms)
            query.reply(key, encode(rep))
            served += 1
    queryable.undeclare()
    ctx.log.info("served %d batches", served)
    return 0


if __name__ == "__main__":
    sys.exit(main(SERVICE, run))
