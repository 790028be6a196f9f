"""The secure profile over a real loopback bus: the router's access control, not the nodes,
decides who may publish what. Forged alarms and controls are dropped under `secure` and
delivered under `dev` (the same test, so it can fail either way)."""

from __future__ import annotations

import queue
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from rlguard.protocol import Control, EpisodeEnd, ErrorReport, Keys, Score, Transition, decode
from rlguard.services.bus import Bus, BusError
from rlguard.services.commands.certs import make_credentials
from rlguard.services.demo import free_port
from rlguard.services.settings import (
    BusSettings,
    EnvNodeSettings,
    MonitorNodeSettings,
    ProxyNodeSettings,
    VictimNodeSettings,
)
from tests.harness.reliability import SECURE_CONFIG, forged_deliveries, secure_identity

from .conftest import Hub, running_hub

pytestmark = pytest.mark.integration
RUN = "trust"


@pytest.fixture(scope="session")
def credentials(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("secrets")
    make_credentials(out, ["127.0.0.1"])
    return out


def identity(credentials: Path, endpoint: str, user: str) -> BusSettings:
    return secure_identity(credentials, endpoint, user)


@pytest.fixture
def secure_hub(credentials: Path) -> Iterator[Hub]:
    with running_hub(profile="secure", zenoh_config=SECURE_CONFIG,
                     usrpwd_dictionary=credentials / "users.txt") as h:
        yield h


def _received(bus: Bus, count: int, timeout_s: float) -> list[tuple[str, object]]:
    got: list[tuple[str, object]] = []
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and len(got) < count:
        try:
            delivery = bus.inbox.get(timeout=0.05)
        except queue.Empty:
            continue
        got.append((delivery.channel, decode(delivery.payload)))
    return got


@pytest.mark.parametrize(("receiver", "forger"), [("victim", "observer"),
                                                   ("observer", "victim")])
def test_forged_alarm_and_control_dropped_under_secure(secure_hub: Hub, credentials: Path,
                                                       receiver: str, forger: str) -> None:
    """An authenticated identity without the right cannot alarm or stop anyone."""
    ep = secure_hub.endpoint
    counts = forged_deliveries(
        identity(credentials, ep, receiver), identity(credentials, ep, forger),
        {"alarm": identity(credentials, ep, "monitor"),
         "control": identity(credentials, ep, "operator")})
    assert counts == {"forged_alarms": 0, "forged_controls": 0, "authorised_alarms": 1,
                      "authorised_controls": 1}


def test_forged_alarm_and_control_delivered_under_dev(hub: Hub) -> None:
    """The same forgery on the dev profile works: dev protects nothing."""
    client = hub.client()
    counts = forged_deliveries(client, client, {"alarm": client, "control": client})
    assert counts == {"forged_alarms": 1, "forged_controls": 1, "authorised_alarms": 1,
                      "authorised_controls": 1}


def test_wrong_or_missing_credentials_cannot_join(secure_hub: Hub, tmp_path: Path) -> None:
    wrong = tmp_path / "wrong.password"
    wrong.write_text("not-the-password\n")
    with pytest.raises(BusError, match="cannot open"):
        Bus(BusSettings(profile="secure", connect=[secure_hub.endpoint], username="monitor",
                        password_file=wrong, connect_timeout_s=1))
    with pytest.raises(BusError, match="cannot open"):
        Bus(BusSettings(connect=[secure_hub.endpoint], connect_timeout_s=1))


def test_the_whole_system_runs_under_secure(secure_hub: Hub, credentials: Path,
                                            cartpole_partition: Path) -> None:
    """Every node with its own identity: one clean episode, every transition scored once."""
    ep = secure_hub.endpoint
    keys = Keys(RUN)
    with Bus(identity(credentials, ep, "observer")) as observer:
        for channel, key in (("end", keys.episode_end), ("score", keys.score),
                             ("perceived", keys.perceived_stream), ("error", keys.error("*"))):
            observer.subscribe(key, channel)
        secure_hub.start("monitor", MonitorNodeSettings(
            run_id="*", partition=cartpole_partition, idle_timeout_s=30,
            bus=identity(credentials, ep, "monitor")))
        secure_hub.start("proxy", ProxyNodeSettings(
            run_id=RUN, attack="none", idle_timeout_s=30, bus=identity(credentials, ep, "proxy")))
        secure_hub.start("victim", VictimNodeSettings(
            run_id=RUN, idle_timeout_s=30, bus=identity(credentials, ep, "victim")))
        secure_hub.start("env", EnvNodeSettings(
            run_id=RUN, episodes=1, seed=3, idle_timeout_s=30,
            await_nodes=["proxy", "victim", "monitor"], bus=identity(credentials, ep, "env")))
        seen: list[tuple[str, object]] = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            seen += _received(observer, 10_000, 0.2)
            ends = [m for _, m in seen if isinstance(m, EpisodeEnd)]
            if ends and sum(isinstance(m, Score) for _, m in seen) >= ends[0].steps:
                break
    (end,) = [m for _, m in seen if isinstance(m, EpisodeEnd)]
    assert end.outcome == "truncated" or end.outcome == "terminated"
    scores = sorted(m.global_step for _, m in seen if isinstance(m, Score))
    assert scores == list(range(end.steps))
    assert sum(isinstance(m, Transition) for _, m in seen) == end.steps
    assert not [m for _, m in seen if isinstance(m, ErrorReport)]
    with Bus(identity(credentials, ep, "operator")) as operator:
        operator.publish(Keys.any_run().control("monitor"),
                         Control(run_id=RUN, command="stop"))


def test_forged_alarm_and_control_dropped_over_mtls(credentials: Path) -> None:
    """The secure profile on a tls/ endpoint: mTLS (CA-signed client certificates) + usrpwd."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    tls = {"tls_root_ca": credentials / "ca.pem"}

    def who(user: str) -> BusSettings:
        return BusSettings(profile="secure", connect=[endpoint], username=user,
                           password_file=credentials / f"{user}.password",
                           tls_certificate=credentials / f"{user}.pem",
                           tls_private_key=credentials / f"{user}.key", **tls)

    router = BusSettings(mode="router", profile="secure", zenoh_config=SECURE_CONFIG,
                         listen=[endpoint], connect=[],
                         usrpwd_dictionary=credentials / "users.txt",
                         tls_certificate=credentials / "router.pem",
                         tls_private_key=credentials / "router.key", **tls)
    with Bus(router):
        counts = forged_deliveries(who("victim"), who("observer"),
                                   {"alarm": who("monitor"), "control": who("operator")})
        assert counts == {"forged_alarms": 0, "forged_controls": 0, "authorised_alarms": 1,
                          "authorised_controls": 1}
        # Right password, but no CA and no certificate: no session on the tls/ endpoint.
        with pytest.raises(BusError, match="cannot open"):
            Bus(BusSettings(profile="secure", connect=[endpoint], username="monitor",
                            password_file=credentials / "monitor.password",
                            connect_timeout_s=1))


def test_only_the_monitor_identity_can_declare_a_monitor_token(secure_hub: Hub,
                                                               credentials: Path) -> None:
    """The fail-safe trusts `alive/monitor/<partition>`: a forged token must not be seen."""
    ep = secure_hub.endpoint
    with Bus(identity(credentials, ep, "victim")) as victim:
        with Bus(identity(credentials, ep, "observer")) as forger:
            forger.announce(RUN, "monitor", "0123456789ab")
            time.sleep(0.5)
            assert victim.alive_nodes(RUN) == set()
        with Bus(identity(credentials, ep, "monitor")) as monitor:
            monitor.announce(RUN, "monitor", "0123456789ab")
            assert not victim.await_nodes(RUN, ["monitor"], timeout_s=5)
