"""The bus across machines: TLS and access control (certificates made here), the start-up refusals, a hub port
held by a foreign process."""

import json
import os
import shutil
import socket
import subprocess
import sys
import threading
import time

import pytest
import zenoh
from replay_support import make_sample, wait_for

from core.bus import open_session, require_secure_bus
from core.bus_acl import hub_config, member_config
from core.config import BusConfig
from core.errors import ConfigError
from replay import codec
from replay.client import ReplayClient
from replay.config import ReplayConfig
from replay.daemon import ReplayDaemon
from replay.schema import REPLAY_SAMPLES, key
from replay.store import ReplayReader
from tests.support import free_port

pytestmark = pytest.mark.timeout(120)
KEY = b"k"


def make_certs(out, names) -> None:
    """A CA and one certificate per name (its common name; valid for localhost) with openssl."""
    def run(*args):
        subprocess.run(["openssl", *args], check=True, capture_output=True, cwd=out)

    run("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout", "ca.key",
        "-out", "ca.pem", "-days", "2", "-subj", "/CN=dslp-test-ca")
    for n in names:
        (out / f"{n}.ext").write_text("subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
                                      "extendedKeyUsage=serverAuth,clientAuth\n")
        run("req", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes", "-keyout", f"{n}.key",
            "-out", f"{n}.csr", "-subj", f"/CN={n}")
        run("x509", "-req", "-in", f"{n}.csr", "-CA", "ca.pem", "-CAkey", "ca.key", "-CAcreateserial", "-out",
            f"{n}.pem", "-days", "2", "-extfile", f"{n}.ext")


def write(path, conf: dict):
    path.write_text(json.dumps(conf, indent=2))
    return BusConfig(zenoh_config_file=str(path))


@pytest.fixture
def fleet(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed")
    names = ("hub", "r1", "r2", "rogue", "learner")
    make_certs(tmp_path, names)
    endpoint = f"tls/localhost:{free_port()}"
    c = {n: (tmp_path / "ca.pem", tmp_path / f"{n}.pem", tmp_path / f"{n}.key") for n in names}
    return {
        "hub": write(tmp_path / "hub.json5", hub_config([endpoint], *c["hub"], robots=["r1", "r2"])),
        **{n: write(tmp_path / f"{n}.json5", member_config([endpoint], *c[n])) for n in names[1:]},
        "endpoint": endpoint, "dir": tmp_path,
    }


def test_tls_and_access_control_let_each_robot_publish_only_under_its_own_keys(fleet, tmp_path) -> None:
    stop = threading.Event()
    with open_session(fleet["hub"]) as hub, open_session(fleet["r1"]) as r1, open_session(fleet["r2"]) as r2, \
            open_session(fleet["rogue"]) as rogue:
        daemon = threading.Thread(target=ReplayDaemon(hub, tmp_path / "store", ReplayConfig()).serve, args=(stop,))
        daemon.start()
        try:
            c1 = ReplayClient(r1, "r1", tmp_path / "r1.lmdb", ReplayConfig(resend_after_s=0.5))
            c2 = ReplayClient(r2, "r2", tmp_path / "r2.lmdb", ReplayConfig(resend_after_s=0.5))
            c1.send(make_sample("r1", 0))
            c2.send(make_sample("r2", 0))
            wait_for(lambda: c1.acked == 1 and c2.acked == 1, what="both robots' acks over TLS")
            assert c1.resume_seq() == 1
            # r1 forges r2's samples, and a certificate no rule names publishes as r1: the hub drops both
            r1.put(key(REPLAY_SAMPLES, robot="r2"), codec.encode(make_sample("r2", 1)))
            rogue.put(key(REPLAY_SAMPLES, robot="r1"), codec.encode(make_sample("r1", 1)))
            c2.send(make_sample("r2", 2))  # a later good sample: the forged ones had their chance to arrive
            wait_for(lambda: c2.acked == 2, what="r2's next ack")
            time.sleep(0.3)
            c1.close()
            c2.close()
        finally:
            stop.set()
            daemon.join()
    reader = ReplayReader(tmp_path / "store")
    assert sorted(reader.newest_keys(10)) == [("r1", 0), ("r2", 0), ("r2", 2)]
    reader.close()


def test_weights_reach_robots_through_the_rules_and_a_robot_cannot_announce(fleet, tmp_path) -> None:
    from test_inference import small_net

    from agent.weights.manifest import MODEL_ANNOUNCE
    from agent.weights.watch import WeightsWatcher
    from learner.publisher import WeightsPublisher
    from learner.weights import WeightsDir

    weights = WeightsDir(tmp_path / "weights")
    v1 = weights.save(small_net(1), parent=None, step=1)
    forged = weights.save(small_net(2), parent=1, step=2)  # bytes the robot could serve itself
    with open_session(fleet["hub"]), open_session(fleet["learner"]) as learner, open_session(fleet["r1"]) as r1, \
            open_session(fleet["r2"]) as r2:
        publisher = WeightsPublisher(learner, WeightsDir(tmp_path / "weights"))
        live: list[int] = []
        watcher = WeightsWatcher(r2, lambda net, m, arrival: live.append(m.version), current=0, hmac_key=None,
                                 timeout_s=5.0)
        publisher.announce(v1)
        wait_for(lambda: live == [1], what="v1 through the hub's rules")
        r1.put(MODEL_ANNOUNCE, forged.to_json())  # a robot announcing weights: dropped at the hub
        time.sleep(1.0)
        watcher.close()
        publisher.close()
    assert live == [1] and not watcher.refused


def test_plain_tcp_and_a_foreign_ca_cannot_join(fleet, tmp_path) -> None:
    other = tmp_path / "other"
    other.mkdir()
    make_certs(other, ["r1"])  # the right name from the wrong CA
    forged = write(tmp_path / "forged.json5", member_config([fleet["endpoint"]], other / "ca.pem", other / "r1.pem",
                                                            other / "r1.key"))
    with open_session(fleet["hub"]) as hub:
        got = []
        sub = hub.declare_subscriber("dslp/**", lambda s: got.append(str(s.key_expr)))
        with pytest.raises(ConfigError, match="Unable to connect"):  # the hub refuses its certificate
            open_session(forged)
        plain = BusConfig(mode="client", connect=(fleet["endpoint"].replace("tls/", "tcp/"),), hub_endpoint="")
        with pytest.raises(zenoh.ZError, match="Unable to connect"):  # no link opens on a TLS-only hub
            with open_session(plain) as s:
                s.put("dslp/r1/status", b"{}")
        time.sleep(0.3)
        sub.undeclare()
    assert got == []


def test_start_up_refuses_an_open_bus_beyond_loopback(fleet, tmp_path) -> None:
    require_secure_bus(BusConfig(), None, "DSLP_WEIGHTS_KEY")  # loopback: nothing needed
    require_secure_bus(BusConfig(hub_endpoint="tcp/[::1]:7447", listen=("tcp/localhost:0",)), None, "K")
    wide = BusConfig(hub_endpoint="tcp/0.0.0.0:7447")
    with pytest.raises(ConfigError, match=r"\$DSLP_WEIGHTS_KEY is unset"):
        require_secure_bus(wide, None, "DSLP_WEIGHTS_KEY")
    with pytest.raises(ConfigError, match="plain TCP"):
        require_secure_bus(wide, KEY, "DSLP_WEIGHTS_KEY")
    with pytest.raises(ConfigError, match="multicast"):
        require_secure_bus(BusConfig(multicast_scouting=True), None, "DSLP_WEIGHTS_KEY")
    hub = json.loads((fleet["dir"] / "hub.json5").read_text()) | {"listen": {"endpoints": ["tls/0.0.0.0:7447"]}}
    robot = json.loads((fleet["dir"] / "r1.json5").read_text()) | {"connect": {"endpoints": ["tls/hub.lan:7447"]}}
    with pytest.raises(ConfigError, match="DSLP_WEIGHTS_KEY is unset"):
        require_secure_bus(write(tmp_path / "robot.json5", robot), None, "DSLP_WEIGHTS_KEY")
    require_secure_bus(write(tmp_path / "robot.json5", robot), KEY, "DSLP_WEIGHTS_KEY")  # TLS client, signed
    require_secure_bus(write(tmp_path / "wide_hub.json5", hub), KEY, "DSLP_WEIGHTS_KEY")  # TLS router, ACL
    del hub["access_control"]
    with pytest.raises(ConfigError, match="access_control"):
        require_secure_bus(write(tmp_path / "no_acl.json5", hub), KEY, "DSLP_WEIGHTS_KEY")
    robot["transport"]["link"]["protocols"] = ["tls", "tcp"]
    with pytest.raises(ConfigError, match="TLS or QUIC only"):
        require_secure_bus(write(tmp_path / "tcp.json5", robot), KEY, "DSLP_WEIGHTS_KEY")


def test_the_agent_refuses_to_start_on_an_open_wide_bus(tmp_path, monkeypatch) -> None:
    from agent.config import AgentSettings
    from agent.pipeline import run_agent

    monkeypatch.delenv("DSLP_WEIGHTS_KEY", raising=False)
    settings = AgentSettings(bus=BusConfig(hub_endpoint=f"tcp/0.0.0.0:{free_port()}"))
    with pytest.raises(ConfigError, match="DSLP_WEIGHTS_KEY"):
        run_agent(settings, out=tmp_path / "run", duration_s=1.0)
    assert not (tmp_path / "run").exists()  # refused before anything started


def test_the_learner_refuses_to_start_on_an_open_wide_bus(tmp_path) -> None:
    config = tmp_path / "config.toml"
    config.write_text(f'[bus]\nhub_endpoint = "tcp/0.0.0.0:{free_port()}"\n')
    env = {k: v for k, v in os.environ.items() if k != "DSLP_WEIGHTS_KEY"}
    done = subprocess.run([sys.executable, "-m", "learner.cli", "--replay", str(tmp_path / "replay"), "--config",
                           str(config), "--out", str(tmp_path / "out")], env=env, capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 2, done.stderr
    assert "DSLP_WEIGHTS_KEY is unset" in done.stderr + done.stdout
    assert not (tmp_path / "out").exists()  # refused before anything started


def test_a_hub_port_held_by_a_process_that_is_no_zenoh_peer_is_refused() -> None:
    with socket.socket() as squatter:
        squatter.bind(("127.0.0.1", 0))
        squatter.listen()
        endpoint = f"tcp/127.0.0.1:{squatter.getsockname()[1]}"
        with pytest.raises(ConfigError, match="no zenoh peer"):
            open_session(BusConfig(hub_endpoint=endpoint))


@pytest.mark.skipif(os.geteuid() != 0, reason="needs root to listen as another user")
def test_a_hub_port_held_by_another_user_is_refused() -> None:
    port = free_port()
    code = ("import os, socket, sys, time; os.setuid(65534); s = socket.socket(); "
            "s.bind(('127.0.0.1', int(sys.argv[1]))); s.listen(); print('up', flush=True); time.sleep(30)")
    proc = subprocess.Popen([sys.executable, "-c", code, str(port)], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "up"
        with pytest.raises(ConfigError, match="user id 65534"):
            open_session(BusConfig(hub_endpoint=f"tcp/127.0.0.1:{port}"))
    finally:
        proc.kill()
        proc.wait()
