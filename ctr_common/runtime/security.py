"""Who may join a run's bus and what each member may do on it (docs/security.md).

Two layers, both on by default (``[bus] security = "password"``):

* **Authentication.** The launcher draws, for every run, a user name, a random password and
  a Zenoh id (ZID) for each member: every service process, the launcher itself, and one
  ``operator`` (``ctr driver reset``). They are written to ``<run_dir>/secrets/`` (mode
  0700, files 0600; never on a command line). Every node of the run (the launcher's router
  and each peer) holds the run's user dictionary and refuses a link from anybody who cannot
  present a valid user and password: an anonymous client, or a process of another run, is
  refused at connect.
* **Access control, default deny**, in every node. Each member's ZID is a subject with the
  few keys it may put, query, answer or announce: only the controller puts
  ``joints/servo_jp``, only the driver ``joints/measured_js``, only the launcher
  ``run/control``, only the workers answer ``model/<name>/solve``. Reading (subscribing) is
  open to every member. The launcher's session is the run's router and its root of trust
  (it drew the secrets): it checks each member at its own ingress, and the nodes behind it
  take what it forwards.

A ZID is what Zenoh knows of the far end of every link (a user name is only known on the
side that accepted the link, so peers could not match it), and ZIDs are not secret: the
access rules keep members to their roles (a misconfigured or buggy service cannot command the
robot); they are not a defence against a member whose process is compromised, which holds the
run's dictionary. The application layer adds run ids, sources and sequence numbers on top
(:class:`ctr_common.runtime.bus.SenderGuard`).
"""

from __future__ import annotations

import json
import os
import secrets
import stat
from dataclasses import asdict, dataclass
from pathlib import Path

from ctr_common.runtime.keys import Keys

__all__ = ["Member", "RunSecrets", "SecretsError", "role_of", "write_private"]

USERS_FILE = "users.txt"
MEMBERS_FILE = "members.json"

# ACL message types (Zenoh 1.x access control)
_READ = ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"]
_ALL = ["put", "delete", "query", "reply", "declare_queryable", "liveliness_token", *_READ]


class SecretsError(ValueError):
    """A run's secrets folder is missing, unreadable, too open, or malformed."""


@dataclass(frozen=True)
class Member:
    """One member of a run's bus: its role (service kind), Zenoh user, password and id."""

    name: str
    role: str
    user: str
    password: str
    zid: str


def role_of(name: str) -> str:
    """The role of a member name: ``worker3`` -> ``model_worker``, ``camera0`` -> ``camera``."""
    if name.startswith("worker"):
        return "model_worker"
    if name.startswith("camera"):
        return "camera"
    return name


@dataclass(frozen=True)
class Grants:
    """What a role may do, as key expressions: put, query, answer queries on, announce."""

    put: tuple[str, ...] = ()
    query: tuple[str, ...] = ()
    answer: tuple[str, ...] = ()
    token: tuple[str, ...] = ()


def grants(member: Member, keys: Keys, plant_measures: bool) -> Grants:
    """The keys ``member`` may write, by its role (the table in docs/security.md)."""
    r, n = member.role, member.name
    if r == "launcher":
        return Grants(put=(keys.run_control, keys.driver_reset),
                      token=(keys.launcher_alive, keys.run_started))
    if r == "operator":
        return Grants(put=(keys.driver_reset,))
    if r == "controller":
        return Grants(put=(keys.servo_jp, keys.status("controller"), keys.pose_reached),
                      query=(keys.solve("*"),), token=(keys.alive("controller"),))
    if r == "motor_driver":
        return Grants(put=(keys.measured_js, keys.status("motor_driver")),
                      token=(keys.alive("motor_driver"),))
    if r == "plant":
        return Grants(put=(keys.truth, *((keys.measured_cp,) if plant_measures else ())),
                      token=(keys.alive("plant"),))
    if r == "camera":
        cam = n[len("camera"):]
        return Grants(put=(keys.detection(cam), keys.centreline(cam)),
                      answer=(keys.camera_info(cam),),
                      token=(keys.alive(n),))
    if r == "triangulation":
        return Grants(put=(keys.measured_cp, keys.tip_unavailable),
                      query=(keys.camera_info("*"),), token=(keys.alive("triangulation"),))
    if r == "model_worker":
        return Grants(answer=(keys.solve(n),), token=(keys.worker_alive(n),))
    if r == "shape_collector":
        return Grants(query=(keys.camera_info("*"),), token=(keys.alive("shape_collector"),))
    raise ValueError(f"no bus role for member {n!r}")


@dataclass(frozen=True)
class RunSecrets:
    """The credentials of one run's members (see the module text)."""

    run_id: str
    robot_key: str
    plant_measures: bool
    members: dict[str, Member]
    folder: Path

    @classmethod
    def generate(cls, folder: Path, run_id: str, robot_key: str, names: list[str],
                 plant_measures: bool) -> RunSecrets:
        """Fresh credentials for ``names`` (plus ``launcher`` and ``operator``), written to
        ``folder`` (created 0700, files 0600)."""
        members = {}
        for name in dict.fromkeys(["launcher", "operator", *names]):
            members[name] = Member(name=name, role=role_of(name), user=f"{name}-{run_id[:8]}",
                                   password=secrets.token_urlsafe(24),
                                   zid=_zid())
        folder.mkdir(parents=True, exist_ok=True)
        os.chmod(folder, 0o700)
        out = cls(run_id=run_id, robot_key=robot_key, plant_measures=plant_measures,
                  members=members, folder=folder)
        write_private(folder / USERS_FILE,
                       "".join(f"{m.user}:{m.password}\n" for m in members.values()))
        write_private(folder / MEMBERS_FILE, json.dumps({
            "run_id": run_id, "robot_key": robot_key, "plant_measures": plant_measures,
            "members": [asdict(m) for m in members.values()]}, indent=1))
        return out

    @classmethod
    def load(cls, folder: Path) -> RunSecrets:
        """Read a run's secrets; SecretsError naming what is wrong."""
        folder = Path(folder)
        path = folder / MEMBERS_FILE
        try:
            mode = path.stat().st_mode
            raw = json.loads(path.read_text())
        except OSError as exc:
            raise SecretsError(f"cannot read the run's secrets {path}: {exc.strerror}") from exc
        except json.JSONDecodeError as exc:
            raise SecretsError(f"{path} is not JSON: {exc}") from exc
        if mode & (stat.S_IRWXG | stat.S_IRWXO):
            raise SecretsError(f"{path} is readable by others (mode {stat.filemode(mode)}); "
                               "it must be 0600")
        try:
            members = {m["name"]: Member(**m) for m in raw["members"]}
            return cls(run_id=str(raw["run_id"]), robot_key=str(raw["robot_key"]),
                       plant_measures=bool(raw["plant_measures"]), members=members,
                       folder=folder)
        except (KeyError, TypeError) as exc:
            raise SecretsError(f"{path} is malformed: {exc!r}") from exc

    def member(self, name: str) -> Member:
        try:
            return self.members[name]
        except KeyError:
            raise SecretsError(f"{name!r} is not a member of run {self.run_id} "
                               f"(members: {', '.join(self.members)})") from None

    def zenoh_settings(self, name: str) -> dict[str, object]:
        """Config entries (path -> value) that make ``name``'s session a member of the run."""
        m = self.member(name)
        return {"id": m.zid,
                "transport/auth/usrpwd": {"user": m.user, "password": m.password,
                                          "dictionary_file": str(self.folder / USERS_FILE)},
                "access_control": self.access_control()}

    def access_control(self) -> dict[str, object]:
        """The run's access-control document (the same in every node)."""
        keys = Keys(self.robot_key, self.run_id)
        everyone = sorted(m.zid for m in self.members.values())
        rules = [
            # what a node sends to a member, and a member's subscriptions: open within the run
            {"id": "to-members", "messages": _ALL, "flows": ["egress"], "permission": "allow",
             "key_exprs": [keys.all]},
            {"id": "members-read", "messages": _READ, "flows": ["ingress"],
             "permission": "allow", "key_exprs": [keys.all]},
        ]
        # the launcher's session is the router: what it forwards was checked at its own
        # ingress against the member who sent it, so the nodes behind it take it as is
        rules.append({"id": "router-forwards", "messages": _ALL, "flows": ["ingress"],
                      "permission": "allow", "key_exprs": [keys.all]})
        subjects = [{"id": "members", "zids": everyone},
                    {"id": "router", "zids": [self.members["launcher"].zid]}]
        policies = [{"rules": ["to-members", "members-read"], "subjects": ["members"]},
                    {"rules": ["router-forwards"], "subjects": ["router"]}]
        for m in self.members.values():
            g = grants(m, keys, self.plant_measures)
            ids = []
            for kind, messages, exprs in (("put", ["put", "delete"], g.put),
                                          ("query", ["query"], g.query),
                                          ("answer", ["declare_queryable", "reply"], g.answer),
                                          ("token", ["liveliness_token"], g.token)):
                if exprs:
                    ids.append(f"{m.name}-{kind}")
                    rules.append({"id": ids[-1], "messages": messages, "flows": ["ingress"],
                                  "permission": "allow", "key_exprs": list(exprs)})
            if ids:
                subjects.append({"id": m.name, "zids": [m.zid]})
                policies.append({"rules": ids, "subjects": [m.name]})
        return {"enabled": True, "default_permission": "deny", "rules": rules,
                "subjects": subjects, "policies": policies}


def _zid() -> str:
    """A random Zenoh id (16 bytes, hex; never all zero)."""
    return "1" + secrets.token_hex(15)  # 31 hex digits; the leading 1 keeps it non-zero


def write_private(path: Path, data: str | bytes) -> None:
    """Write a secret (a password file, a private key): created 0600, never readable by
    others, not even for a moment."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as fh:
        fh.write(data.encode() if isinstance(data, str) else data)
    os.chmod(path, 0o600)
