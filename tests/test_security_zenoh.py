"""Zenoh access control, as docs/SECURITY.md configures it: user/password authentication and TLS with
client certificates (mTLS). With them on, a session without the credentials gets no transport at
all, so its poses never reach the ground station's fusion and its disturbances never reach the
plant; with them, flights fly. Certificates are made per test session with the ``openssl`` CLI.

Keys (zenoh 1.10): ``transport/auth/usrpwd/{user,password,dictionary_file}``,
``transport/link/tls/{root_ca_certificate,listen_private_key,listen_certificate,enable_mtls,
connect_private_key,connect_certificate}``; the ground station sets them in ``zenoh.extra``, the
plant in ``zenoh_extra`` (``[sim.zenoh_extra]`` with ``gcs fly --sim``)."""

from __future__ import annotations

import json
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from gcs.core.config import load_config
from gcs.core.fusion import Fusion
from gcs.io.mocap_zenoh import MocapSubscriber
from gcs.wire import simproto
from gcs.wire.cdr import encode_pose_stamped
from gcs.wire.zenoh_conf import ZenohOptions, as_options, open_session
from tests.helpers import free_tcp_port, wait_for
from tests.test_fault_tools import PlantProc, plants  # noqa: F401  (fixture)
from tests.test_fly_e2e import fly_command, read_truth

KEY = "vrpn_mocap/drone1/pose"
AUTH = "transport/auth/usrpwd/"
TLS = "transport/link/tls/"


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A lab CA and two certificates it signed (plant: server; gcs: client), valid for localhost
    and 127.0.0.1, plus a self-signed 'rogue' certificate and a usrpwd dictionary file."""
    openssl = shutil.which("openssl")
    assert openssl is not None, "the openssl CLI is needed to make test certificates (apt-get install openssl)"
    d = tmp_path_factory.mktemp("pki")
    (d / "san.cnf").write_text("subjectAltName = DNS:localhost, IP:127.0.0.1\n")

    def run(*args: str) -> None:
        subprocess.run([openssl, *args], cwd=d, check=True, capture_output=True, timeout=60)

    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=lab-ca")
    for name in ("plant", "gcs"):
        run("req", "-newkey", "rsa:2048", "-nodes", "-keyout", f"{name}.key", "-out", f"{name}.csr",
            "-subj", f"/CN={name}")
        run("x509", "-req", "-in", f"{name}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial",
            "-out", f"{name}.pem", "-days", "2", "-extfile", "san.cnf")
    run("req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", "rogue.key", "-out", "rogue.pem", "-days", "2",
        "-subj", "/CN=rogue", "-addext", "subjectAltName = DNS:localhost, IP:127.0.0.1")
    (d / "users.txt").write_text("gcs:gcs-secret\ndisturb:disturb-secret\nmocap:mocap-secret\n")
    return {p.stem if p.suffix == ".pem" else p.name: p for p in d.iterdir()}


def usrpwd(user: str, password: str, dictionary: Path | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {AUTH + "user": user, AUTH + "password": password}
    if dictionary is not None:
        out[AUTH + "dictionary_file"] = str(dictionary)
    return out


def tls_server(pki: dict[str, Path], name: str = "plant") -> dict[str, Any]:
    return {TLS + "root_ca_certificate": str(pki["ca"]), TLS + "listen_private_key": str(pki[f"{name}.key"]),
            TLS + "listen_certificate": str(pki[name]), TLS + "enable_mtls": True}


def tls_client(pki: dict[str, Path], name: str | None = "gcs") -> dict[str, Any]:
    out: dict[str, Any] = {TLS + "root_ca_certificate": str(pki["ca"])}
    if name is not None:
        out.update({TLS + "enable_mtls": True, TLS + "connect_private_key": str(pki[f"{name}.key"]),
                    TLS + "connect_certificate": str(pki[name])})
    return out


class Sessions:
    """Zenoh sessions opened by a test, all closed at the end."""

    def __init__(self) -> None:
        self.opened: list[Any] = []

    def open(self, opts: ZenohOptions) -> Any:
        s = open_session(opts)
        self.opened.append(s)
        return s

    def close(self) -> None:
        for s in self.opened:
            try:
                s.close()
            except Exception:  # already closed by the test
                pass


@pytest.fixture
def sessions() -> Iterator[Sessions]:
    s = Sessions()
    try:
        yield s
    finally:
        s.close()


def _peers(session: Any) -> list[Any]:
    return list(session.info.peers_zid())


def _connected(session: Any, timeout_s: float = 10.0) -> None:
    wait_for(lambda: bool(_peers(session)), timeout_s, "the authenticated session to connect")


CONNECT_GRACE_S = 2.0  # zenoh retries a connection within this; a refused one still has no peer after it


def _refused(session: Any) -> bool:
    """No transport to anyone, still, after the time an accepted session needs to connect."""
    deadline = time.monotonic() + CONNECT_GRACE_S
    while time.monotonic() < deadline:
        if _peers(session):
            return False
        time.sleep(0.05)
    return True


# --- the ground station's side: poses ---------------------------------------------------------------


@pytest.mark.parametrize("scheme", ["usrpwd", "mtls"])
def test_poses_from_a_session_without_credentials_never_reach_the_fusion(
        pki: dict[str, Path], sessions: Sessions, scheme: str) -> None:
    port = free_tcp_port()
    if scheme == "usrpwd":
        ep = f"tcp/127.0.0.1:{port}"
        gcs_extra = usrpwd("gcs", "gcs-secret", pki["users.txt"])
        good, bad = [usrpwd("mocap", "mocap-secret")], [{}, usrpwd("mocap", "wrong"), usrpwd("nobody", "x")]
    else:
        ep = f"tls/localhost:{port}"
        gcs_extra = tls_server(pki, "gcs")
        good = [tls_client(pki, "plant")]  # a certificate of the lab's CA
        bad = [tls_client(pki, None), {TLS + "root_ca_certificate": str(pki["ca"]), TLS + "enable_mtls": True,
                                       TLS + "connect_private_key": str(pki["rogue.key"]),
                                       TLS + "connect_certificate": str(pki["rogue"])}]
    # The ground station's own config path: zenoh.listen + zenoh.extra -> options -> session.
    cfg = load_config(None, {"zenoh.connect": [], "zenoh.listen": [ep], "zenoh.extra": gcs_extra})
    gcs = sessions.open(cfg.zenoh.options())
    fusion = Fusion(cfg.sources, cfg.fusion)
    arrivals: list[bytes] = []

    def on_sample(idx: int, payload: bytes) -> None:
        arrivals.append(payload)
        fusion.add_sample(idx, time.monotonic(), payload)

    sub = MocapSubscriber(gcs, [s.key for s in cfg.sources], on_sample)
    try:
        rogues = [sessions.open(as_options(connect=[ep], extra=extra)) for extra in bad]
        for r in rogues:
            assert _refused(r), "a session without valid credentials got a transport"
            r.put(KEY, encode_pose_stamped(1.0, (5.0, 5.0, 5.0), (0.0, 0.0, 0.0, 1.0)))
        mocap = sessions.open(as_options(connect=[ep], extra=good[0]))
        _connected(mocap)
        for k in range(20):
            mocap.put(KEY, encode_pose_stamped(2.0 + k / 120.0, (0.1, 0.2, 1.0), (0.0, 0.0, 0.0, 1.0)))
        wait_for(lambda: len(arrivals) >= 20, 10.0, "the authenticated mocap's poses")
        assert len(arrivals) == 20 and sub.received == [20]
        pose = fusion.fuse(time.monotonic())
        assert pose is not None and [float(c) for c in pose.pos_enu_m] == [0.1, 0.2, 1.0]
    finally:
        sub.close()


# --- the plant's side: disturbances ----------------------------------------------------------------------


def _disturb(session: Any, timeout_s: float = 2.0, source: str = "test") -> list[dict[str, Any]]:
    req = simproto.Disturbance(kind="impulse", axis="z", value=-0.4, source=source).to_json()
    replies = session.get(simproto.disturb_key("drone1"), payload=req, timeout=timeout_s)
    out = []
    for reply in replies:
        if reply.ok is not None:
            out.append(json.loads(reply.ok.payload.to_bytes()))
    return out


@pytest.mark.parametrize("scheme", ["usrpwd", "mtls"])
def test_disturbances_from_a_session_without_credentials_never_reach_the_plant(
        tmp_path: Path, pki: dict[str, Path], plants: list[PlantProc], sessions: Sessions,  # noqa: F811
        scheme: str) -> None:
    if scheme == "usrpwd":
        ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        plant_extra = usrpwd("plant", "plant-secret", pki["users.txt"])
        good, bad = usrpwd("disturb", "disturb-secret"), [{}, usrpwd("disturb", "guess")]
    else:
        ep = f"tls/localhost:{free_tcp_port()}"
        plant_extra = tls_server(pki)
        good, bad = tls_client(pki), [tls_client(pki, None), tls_client(pki, "rogue")]
    plant = PlantProc(tmp_path, {"zenoh_listen": [ep], "zenoh_extra": plant_extra})
    plants.append(plant)
    # An authenticated observer of the plant's event stream (every disturbance it applies or refuses
    # is published there), connected before any rogue tries.
    observer = sessions.open(as_options(connect=[ep], extra=good))
    _connected(observer)
    heard: list[dict[str, Any]] = []
    sub = observer.declare_subscriber(simproto.events_key("drone1"),
                                      lambda s: heard.append(json.loads(s.payload.to_bytes())))
    try:
        for extra in bad:
            rogue = sessions.open(as_options(connect=[ep], extra=extra))
            assert _refused(rogue)
            assert _disturb(rogue, source="rogue") == []
        ok = sessions.open(as_options(connect=[ep], extra=good))
        _connected(ok)
        acks = _disturb(ok, timeout_s=5.0)
        assert len(acks) == 1 and acks[0]["ok"] is True and acks[0]["source"] == "test"
        wait_for(lambda: len(heard) >= 1, 5.0, "the plant's event for the authenticated disturbance")
    finally:
        sub.undeclare()
    plant.stop()
    assert "Traceback" not in plant.stderr_path.read_text()
    # Only the authenticated request reached the plant's queryable and was applied: its own counters
    # (printed when it stops) and its event stream say one, from "test"; nothing from "rogue".
    counters = plant.counters()
    assert counters.get("disturb.received") == 1 and counters.get("disturb.applied") == 1, counters
    assert [e.get("source") for e in heard] == ["test"], heard


# --- end to end ------------------------------------------------------------------------------------------


@pytest.mark.e2e
@pytest.mark.parametrize("scheme", ["usrpwd", "mtls"])
def test_a_sim_flight_with_zenoh_access_control_on_both_ends(tmp_path: Path, pki: dict[str, Path],
                                                             scheme: str) -> None:
    if scheme == "usrpwd":
        ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        gcs_extra, plant_extra = usrpwd("gcs", "gcs-secret"), usrpwd("plant", "plant-secret", pki["users.txt"])
    else:
        ep = f"tls/localhost:{free_tcp_port()}"
        gcs_extra, plant_extra = tls_client(pki), tls_server(pki)

    def table(d: dict[str, Any]) -> str:
        return "\n".join(f"{json.dumps(k)} = {json.dumps(v)}" for k, v in d.items())

    cfg = tmp_path / "secure.toml"
    cfg.write_text(f"[zenoh.extra]\n{table(gcs_extra)}\n\n[sim.zenoh_extra]\n{table(plant_extra)}\n")
    rec = tmp_path / "rec"
    cmd = fly_command(rec, "--sim", "--lockstep", "--config", str(cfg), "--traj", "hover", "--duration", "2")
    cmd[cmd.index("--zenoh-connect") + 1] = ep  # the secured endpoint is the only one
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr
    truth = read_truth(rec / "truth.csv")
    assert truth["z"].max() > 0.9 and truth["landed"][-1] == 1.0


@pytest.mark.parametrize("example", ["zenoh-tls.example.toml", "zenoh-usrpwd.example.toml"])
def test_the_documented_example_configs_load_on_both_ends(example: str, pki: dict[str, Path]) -> None:
    from plant_sim.config import make_config

    path = Path(__file__).parents[1] / "gcs" / "data" / example
    cfg = load_config(path)
    plant = make_config({"zenoh_extra": cfg.sim["zenoh_extra"]})
    # The keys the examples use are those the tests above prove.
    if "tls" in example:
        assert set(cfg.zenoh.extra) == set(tls_client(pki)) and set(plant.zenoh_extra) == set(tls_server(pki))
        assert cfg.zenoh.connect[0].startswith("tls/")
    else:
        assert set(cfg.zenoh.extra) == set(usrpwd("u", "p"))
        assert set(plant.zenoh_extra) == set(usrpwd("u", "p", pki["users.txt"]))
