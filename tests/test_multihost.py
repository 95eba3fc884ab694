"""Two hosts: the robot PC's services in one network namespace, a compute host's worker in
another, joined by a veth pair (real kernel network stack, real TCP between two addresses),
every link mutual TLS with certificates from `ctr keys generate`.

The worker joins with its host's certificate and the run's secrets folder (as copied from the
robot PC) and serves the controller's steps. A host whose certificate is of another CA, the
same worker with another run's secrets, and a plain session are all refused. Skips (saying
why) where namespaces cannot be made (not root, no iproute2).
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from ctr_common.runtime.security import RunSecrets
from tests.test_system import _deploy, _finish, _no_process_left

ROOT = Path(__file__).resolve().parents[1]
ROBOT_IP, WORKER_IP = "10.77.0.1", "10.77.0.2"


def _ip(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)


@pytest.fixture
def two_hosts():
    if shutil.which("ip") is None:
        pytest.skip("no iproute2 'ip' command: cannot make network namespaces")
    tag = f"{os.getpid() % 100000}"
    robot, worker = f"ctr-robot-{tag}", f"ctr-worker-{tag}"
    made = []
    try:
        for ns in (robot, worker):
            r = _ip("netns", "add", ns)
            if r.returncode != 0:
                pytest.skip(f"cannot create network namespaces here: {r.stderr.strip()}")
            made.append(ns)
        steps = [("link", "add", f"veth-r{tag}", "type", "veth", "peer", "name", f"veth-w{tag}"),
                 ("link", "set", f"veth-r{tag}", "netns", robot),
                 ("link", "set", f"veth-w{tag}", "netns", worker),
                 ("-n", robot, "addr", "add", f"{ROBOT_IP}/24", "dev", f"veth-r{tag}"),
                 ("-n", worker, "addr", "add", f"{WORKER_IP}/24", "dev", f"veth-w{tag}"),
                 ("-n", robot, "link", "set", f"veth-r{tag}", "up"),
                 ("-n", worker, "link", "set", f"veth-w{tag}", "up"),
                 ("-n", robot, "link", "set", "lo", "up"),
                 ("-n", worker, "link", "set", "lo", "up")]
        for step in steps:
            r = _ip(*step)
            if r.returncode != 0:
                pytest.skip(f"cannot set up the veth pair ({' '.join(step)}): {r.stderr.strip()}")
        yield robot, worker
    finally:
        for ns in made:
            _ip("netns", "del", ns)  # deletes the veth pair with it


def _in(ns: str, *cmd: str) -> list[str]:
    return ["ip", "netns", "exec", ns, *cmd]


def test_a_worker_on_another_host_serves_the_run_and_strangers_are_refused(tmp_path,
                                                                          two_hosts):
    robot_ns, worker_ns = two_hosts
    # 60 s of trajectory (1200 lockstep steps): the run must outlast the remote worker's start
    # (a 15 s run, 300 steps, once ended before the worker joined, with the faster kernel; it
    # joins near step 300 on an idle machine)
    deploy, port = _deploy(tmp_path, duration_s=60.0, services__model_workers=1,
                           services__remote_workers=("worker-box1",),
                           controller__min_remote_rows=1)  # every batch to the workers
    certs, foreign = tmp_path / "certs", tmp_path / "foreign-certs"
    for folder, hosts in ((certs, ["robot-pc=" + ROBOT_IP, "box1=" + WORKER_IP]),
                          (foreign, ["box1=" + WORKER_IP])):
        subprocess.run([sys.executable, "-m", "services.cli", "keys", "generate", "--out",
                        str(folder), *[a for h in hosts for a in ("--host", h)]],
                       check=True, capture_output=True, timeout=60, cwd=ROOT)
    text = deploy.read_text().replace("tcp/127.0.0.1", f"tls/{ROBOT_IP}").replace(
        'tls_dir = ""', f'tls_dir = "{certs}"').replace('tls_host = ""', 'tls_host = "robot-pc"')
    deploy.write_text(text)
    run_dir = tmp_path / "two-hosts"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    launcher = subprocess.Popen(_in(robot_ns, sys.executable, "-m", "services.cli", "launch",
                                    str(deploy), "--run-dir", str(run_dir), "--quiet"),
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env=env, cwd=ROOT)
    remote = None
    try:
        log = run_dir / "logs" / "controller.log"
        t0 = time.monotonic()
        while not (log.exists() and "running" in log.read_text()):
            assert launcher.poll() is None, launcher.communicate()
            assert time.monotonic() - t0 < 180, "the run did not start"
            time.sleep(0.2)
        # "copied" to the compute host: a folder of its own, as scp would leave it
        copied = tmp_path / "box1-secrets"
        shutil.copytree(run_dir / "secrets", copied)
        bus = json.dumps({"mode": "client", "connect": [f"tls/{ROBOT_IP}:{port}"]})
        worker = [sys.executable, "-m", "services.cli", "service", "model_worker", "--name",
                  "worker-box1", "--deploy", str(deploy), "--bus", bus, "--tls-host", "box1"]
        # the worker joins first, so that it is in the run however long the checks below take
        # (a lockstep run of 300 steps may be over in a few seconds)
        remote = subprocess.Popen(_in(worker_ns, *worker, "--secrets", str(copied)),
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                  env=env, cwd=ROOT)
        # strangers on the compute host: another run's secrets, and no secrets at all
        other = tmp_path / "other-run"
        RunSecrets.generate(other, "9" * 32, "ctr1", ["worker-box1"], True)
        refused = subprocess.run(_in(worker_ns, *worker, "--secrets", str(other)),
                                 capture_output=True, text=True, timeout=120, env=env, cwd=ROOT)
        assert refused.returncode == 1 and "cannot join the run's bus" in refused.stderr
        # the right secrets, but the certificate of another CA: refused at the TLS handshake
        foreign_deploy = tmp_path / "foreign.toml"
        foreign_deploy.write_text(text.replace(str(certs), str(foreign)))
        no_cert = subprocess.run(_in(worker_ns, *[foreign_deploy if a == str(deploy) else a
                                                  for a in worker], "--secrets", str(copied)),
                                 capture_output=True, text=True, timeout=120, env=env, cwd=ROOT)
        assert no_cert.returncode == 1 and "cannot join the run's bus" in no_cert.stderr
        for scheme in ("tcp", "tls"):  # a plain session, and TLS without a certificate
            anon = subprocess.run(_in(worker_ns, sys.executable, "-c", (
                "import zenoh, json; c = zenoh.Config(); c.insert_json5('mode', '\"client\"'); "
                f"c.insert_json5('connect/endpoints', json.dumps(['{scheme}/{ROBOT_IP}:{port}'])"
                "); zenoh.open(c)")), capture_output=True, text=True, timeout=60, env=env)
            assert anon.returncode != 0 and "Unable to connect" in anon.stderr, scheme
        rc, out, err = _finish(launcher, timeout=300)
    finally:
        if launcher.poll() is None:
            launcher.kill()
        if remote is not None and remote.poll() is None:
            remote.terminate()
    served_text = remote.communicate(timeout=30)[0] if remote is not None else ""
    assert rc == 0, out + err
    m = re.search(r"served (\d+) batches", served_text)
    assert m is not None and int(m.group(1)) > 0, served_text
    res = json.loads((run_dir / "results.json").read_text())
    assert res["completed"] and res["controllers"]["reshaping"]["rmse_mm"] < 2.0
    print(f"two hosts: the remote worker served {m.group(1)} batches over mTLS on the veth "
          "pair")
    _no_process_left(run_dir)
