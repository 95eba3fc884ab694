"""Fault injection with real processes and real Zenoh: a member of the run that misbehaves
(here a model worker answering NaN), on top of tests/test_supervision.py and the system tests.
The faulty member is a real session with the run's credentials, started by the test: the one
way to make a worker lie without changing the worker's code."""

from __future__ import annotations

import json
import time

import numpy as np

from ctr_common.runtime.bus import BusConfig, open_session
from ctr_common.runtime.keys import Keys
from ctr_common.runtime.messages import SolveReply, SolveRequest, decode, encode
from ctr_common.runtime.security import RunSecrets
from tests.test_supervision import _started
from tests.test_system import _deploy, _finish, _launch, _no_process_left


def _nan_reply(req: SolveRequest, name: str) -> bytes:
    b = req.Q.shape[0]
    good = encode(SolveReply(tips=np.zeros((b, 3)), ok=np.ones(b, bool), Z=np.zeros((b, 5)),
                             request_id=req.request_id, worker=name, seq=1,
                             stamp=time.time()))
    # every row flagged ok, every tip NaN: what a worker with a broken model would send
    return good.replace(np.zeros((b, 3)).tobytes(), np.full((b, 3), np.nan).tobytes(), 1)


def test_a_worker_answering_nan_is_ignored_and_its_share_moves(tmp_path):
    deploy, port = _deploy(tmp_path, duration_s=6.0, services__model_workers=1,
                           services__remote_workers=("worker-liar",))
    run_dir = tmp_path / "nan-worker"
    proc = _launch(deploy, run_dir)
    secrets_dir = run_dir / "secrets"
    deadline = time.monotonic() + 120
    while not (secrets_dir / "members.json").exists() and time.monotonic() < deadline:
        time.sleep(0.1)
    sec = RunSecrets.load(secrets_dir)
    keys = Keys("ctr1", sec.run_id)
    bus = BusConfig(mode="client", connect=(f"tcp/127.0.0.1:{port}",))
    answered = [0]
    with open_session(bus.with_settings(sec.zenoh_settings("worker-liar"))) as s:
        def on_query(query):
            req = decode(query.payload.to_bytes(), SolveRequest)
            query.reply(keys.solve("worker-liar"), _nan_reply(req, "worker-liar"))
            answered[0] += 1

        q = s.declare_queryable(keys.solve("worker-liar"), on_query)
        token = s.liveliness().declare_token(keys.worker_alive("worker-liar"))
        try:
            _started(run_dir)
            rc, out, err = _finish(proc, timeout=300)
        finally:
            token.undeclare()
            q.undeclare()
    assert rc == 0, out + err
    assert answered[0] > 0
    ctl = (run_dir / "logs" / "controller.log").read_text()
    assert "worker-liar did not answer" in ctl
    res = json.loads((run_dir / "results.json").read_text())
    r = res["controllers"]["reshaping"]
    assert res["completed"] and r["steps"] == 120 and r["rmse_mm"] < 2.0
    print(f"NaN worker: asked {answered[0]} times, run RMSE {r['rmse_mm']:.3f} mm")
    _no_process_left(run_dir)
