"""Least privilege per run over a real loopback bus: the router config `rlguard acl` writes.

A Python router in router mode on 127.0.0.1 (no multicast) with the deployment's config; run
A's identities put on run B's keys (not delivered), B's own identities on the same keys
(delivered: the same test fails if the router lets everything through or nothing). Then a whole
run, every node under its per-run identity and a wildcard monitor, scores every transition.
"""

from __future__ import annotations

import contextlib
import queue
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from rlguard.protocol import Alarm, EpisodeEnd, ErrorReport, Keys, Score, decode, encode
from rlguard.services.bus import Bus, BusError
from rlguard.services.commands.acl import make_deployment
from rlguard.services.demo import free_port
from rlguard.services.settings import (
    BusSettings,
    EnvNodeSettings,
    MonitorNodeSettings,
    ProxyNodeSettings,
    VictimNodeSettings,
)
from tests.harness import security

from .conftest import Hub

pytestmark = pytest.mark.integration


def test_a_runs_identities_cannot_put_into_another_run() -> None:
    result = security.cross_run_puts()
    assert result.attempts == 8
    assert result.delivered_by_attempt == dict.fromkeys(result.delivered_by_attempt, 0)
    assert result.authorised_delivered == result.authorised == 7


@pytest.fixture
def deployment(tmp_path: Path) -> Iterator[tuple[Hub, Path]]:
    folder = tmp_path / "deploy"
    make_deployment(folder, ["run-a", "run-b"])
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = Bus(security.deployment_router(folder, endpoint))
    hub = Hub(bus, endpoint)
    try:
        yield hub, folder
    finally:
        hub.stop.set()
        for thread in hub.threads:
            thread.join(timeout=10)
        bus.close()


def test_a_whole_run_works_under_its_per_run_identities(deployment: tuple[Hub, Path],
                                                        cartpole_partition: Path) -> None:
    hub, folder = deployment
    keys = Keys("run-a")

    def who(name: str):  # type: ignore[no-untyped-def]
        return security.deployment_identity(folder, hub.endpoint, name)

    with Bus(who("observer")) as observer:
        for channel, key in (("end", keys.episode_end), ("score", keys.score),
                             ("error", keys.error("*"))):
            observer.subscribe(key, channel)
        hub.start("monitor", MonitorNodeSettings(run_id="*", partition=cartpole_partition,
                                                 idle_timeout_s=30, bus=who("monitor")))
        hub.start("proxy", ProxyNodeSettings(run_id="run-a", attack="none", idle_timeout_s=30,
                                             bus=who("run-a.proxy")))
        hub.start("victim", VictimNodeSettings(run_id="run-a", idle_timeout_s=30,
                                               bus=who("run-a.victim")))
        hub.start("env", EnvNodeSettings(run_id="run-a", episodes=1, seed=3, idle_timeout_s=30,
                                         await_nodes=["proxy", "victim", "monitor"],
                                         bus=who("run-a.env")))
        seen: list[object] = []
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            with contextlib.suppress(queue.Empty):
                seen.append(decode(observer.inbox.get(timeout=0.2).payload))
            ends = [m for m in seen if isinstance(m, EpisodeEnd)]
            if ends and sum(isinstance(m, Score) for m in seen) >= ends[0].steps:
                break
    (end,) = [m for m in seen if isinstance(m, EpisodeEnd)]
    assert end.outcome in ("terminated", "truncated")
    assert sorted(m.global_step for m in seen if isinstance(m, Score)) == list(range(end.steps))
    assert not [m for m in seen if isinstance(m, ErrorReport)]


def test_under_mtls_the_identity_is_the_password_and_the_certificate_together(
        tmp_path: Path) -> None:
    """`rlguard acl --tls`: a subject matches only the user name and the certificate CN of
    the same identity, so the proxy's certificate with the monitor's password is no monitor."""
    folder = tmp_path / "deploy"
    make_deployment(folder, ["run-a"], tls=True, hosts=["127.0.0.1"])
    endpoint = f"tls/127.0.0.1:{free_port()}"
    router_dir = folder / "router"
    router = security.deployment_router(folder, endpoint).model_copy(update={
        "tls_root_ca": router_dir / "ca.pem", "tls_certificate": router_dir / "router.pem",
        "tls_private_key": router_dir / "router.key"})

    def who(user: str, cert_of: str) -> BusSettings:
        return BusSettings(profile="secure", connect=[endpoint], username=user,
                           password_file=folder / user / "password",
                           tls_root_ca=folder / cert_of / "ca.pem",
                           tls_certificate=folder / cert_of / f"{cert_of}.pem",
                           tls_private_key=folder / cert_of / f"{cert_of}.key",
                           connect_timeout_s=5)

    keys = Keys("run-a")
    with Bus(router), Bus(who("observer", "observer")) as rx:
        rx.subscribe(keys.alarm, "alarm")
        time.sleep(0.3)
        sent = []
        for user, cert_of in (("monitor", "run-a.proxy"), ("monitor", "monitor")):
            try:
                bus = Bus(who(user, cert_of))
            except BusError:
                continue  # turned away at the door: not delivered either
            with bus:
                payload = encode(Alarm(run_id="run-a", episode=0, step=0, global_step=0,
                                       distance=9.0, threshold=1.0, rule="calibrated",
                                       partition_id="0123456789ab", session=cert_of))
                sent.append((cert_of, payload))
                time.sleep(0.3)
                bus.publish_raw(keys.alarm, payload)
                time.sleep(1.0)
        got = set()
        while True:
            try:
                got.add(rx.inbox.get(timeout=0.2).payload)
            except queue.Empty:
                break
    delivered = {cert_of for cert_of, payload in sent if payload in got}
    assert delivered == {"monitor"}
