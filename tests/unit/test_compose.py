"""docker-compose.yml cannot run here (no engine): check that what it runs is valid.

Every node command parses as an `rlguard` invocation; the router is the official zenoh image at
the installed package's version, and the json5 config it mounts opens a (Python) zenoh router,
with the secure override's credentials accepted by it.
"""

from __future__ import annotations

import importlib.metadata
import shlex
from pathlib import Path, PurePosixPath

import pytest
import yaml

from services.bus import Bus
from services.cli import build_parser
from services.commands.certs import make_credentials
from services.commands.node import bus_settings
from services.demo import free_port
from services.settings import BusSettings

REPO = Path(__file__).resolve().parents[2]
NODES = ("monitor", "proxy", "victim", "env")


def _compose(*files: str) -> dict:  # type: ignore[type-arg]
    """The files merged as compose merges services: later keys replace earlier ones."""
    merged: dict = {}  # type: ignore[type-arg]
    for name in files:
        for service, spec in yaml.safe_load((REPO / name).read_text())["services"].items():
            merged.setdefault(service, {}).update(spec)
    return merged


def _host_path(service: dict, container_path: str, host_root: Path) -> Path:  # type: ignore[type-arg]
    """Where a container path of `service` comes from on the host (its volume mounts)."""
    target = PurePosixPath(service.get("working_dir", "/")) / container_path
    for volume in service["volumes"]:
        source, mount, *_ = volume.split(":")
        if target.is_relative_to(mount):
            root = REPO if not source.startswith("./secrets") else host_root
            base = root / source.removeprefix("./secrets").removeprefix("./")
            return base / target.relative_to(mount)
    msg = f"{container_path} is not mounted"
    raise AssertionError(msg)


def test_every_compose_command_parses_and_its_files_exist() -> None:
    """Each node's command is a valid `rlguard` invocation; referenced files are shipped."""
    services = _compose("docker-compose.yml")
    assert {"router", *NODES} <= set(services)
    parser = build_parser()
    for name in NODES:
        service = services[name]
        args = parser.parse_args(service["command"])
        assert callable(args.func), name
        if name == "monitor":
            assert (REPO / args.partition).is_file()
        assert args.connect == ["tcp/router:7447"], name
        if name != "env":  # the env is the job itself: the others are awaited healthy
            check = service["healthcheck"]["test"]
            assert check[:2] == ["CMD", "rlguard"]
            assert parser.parse_args(check[2:]).nodes == name
    env = services["env"]
    assert env["command"][env["command"].index("--await") + 1] == "proxy,victim,monitor"
    assert all(env["depends_on"][n]["condition"] == "service_healthy"
               for n in ("router", "monitor", "proxy", "victim"))
    assert all(services[n]["depends_on"]["router"]["condition"] == "service_healthy"
               for n in NODES)
    assert services["router"]["restart"] == services["monitor"]["restart"] == "unless-stopped"


def test_router_is_the_official_image_at_the_package_version() -> None:
    router = _compose("docker-compose.yml")["router"]
    image, tag = router["image"].split(":")
    assert image == "eclipse/zenoh"
    assert tag == importlib.metadata.version("eclipse-zenoh")
    assert router["command"][0] == "-c"
    assert "7447" in shlex.join(router["healthcheck"]["test"])


def _open_router(config: Path, **extra: object) -> tuple[Bus, str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # loopback only, over the file's 0.0.0.0
    return Bus(BusSettings(mode="router", zenoh_config=config, listen=[endpoint], connect=[],
                           **extra)), endpoint


def test_the_dev_router_config_opens_a_router_nodes_join(tmp_path: Path) -> None:
    router = _compose("docker-compose.yml")["router"]
    config = _host_path(router, router["command"][1], tmp_path)
    assert config == REPO / "config" / "router-dev.json5"
    bus, endpoint = _open_router(config)
    with bus, Bus(BusSettings(connect=[endpoint], connect_timeout_s=5)) as node:
        assert not node.session.is_closed()


def test_the_secure_override_router_accepts_its_nodes_credentials(tmp_path: Path) -> None:
    """The override's router config and each node's credentials, as mounted, work together."""
    services = _compose("docker-compose.yml", "docker-compose.secure.yml")
    router = services["router"]
    config = _host_path(router, router["command"][1], tmp_path)
    assert config == REPO / "config" / "router-secure.json5"
    make_credentials(tmp_path, ["127.0.0.1"])
    users = _host_path(router, "secrets/users.txt", tmp_path)
    assert users == tmp_path / "users.txt"
    bus, endpoint = _open_router(config, profile="secure", usrpwd_dictionary=users)
    parser = build_parser()
    with bus:
        for name in NODES:
            args = parser.parse_args(services[name]["command"])
            assert args.profile == "secure" and args.username == name
            password = _host_path(services[name], str(args.password_file), tmp_path)
            args.connect, args.password_file, args.connect_timeout_s = [endpoint], password, 5
            with Bus(bus_settings(args)) as node:
                assert not node.session.is_closed()
        # Without credentials the same router turns a node away.
        with pytest.raises(Exception, match="cannot open"):
            Bus(BusSettings(connect=[endpoint], connect_timeout_s=1))


def test_prometheus_scrapes_the_ports_the_nodes_serve_and_the_dashboard_reads_their_metrics(
) -> None:
    """deploy/prometheus.yml's targets are the compose nodes' --metrics-port (bound to all
    addresses, in a container), and every series the Grafana dashboard queries is exported."""
    import json
    import re

    from prometheus_client.registry import CollectorRegistry

    from services.metrics import MonitorMetrics, VictimMetrics

    services = _compose("docker-compose.yml")
    prometheus = services["prometheus"]
    config = _host_path(prometheus, "/etc/prometheus/prometheus.yml", REPO)
    assert config == REPO / "deploy" / "prometheus.yml"
    targets = {t for job in yaml.safe_load(config.read_text())["scrape_configs"]
               for static in job["static_configs"] for t in static["targets"]}
    parser = build_parser()
    served = set()
    for name in ("monitor", "victim"):
        args = parser.parse_args(services[name]["command"])
        assert args.metrics_address == "0.0.0.0"
        served.add(f"{name}:{args.metrics_port}")
    assert targets == served
    exported: set[str] = set()
    registries: list[CollectorRegistry] = [MonitorMetrics(lambda: 0).registry,
                                           VictimMetrics().registry]
    for registry in registries:
        for family in registry.collect():
            suffixes = {"counter": ("_total",), "histogram": ("_bucket", "_count", "_sum"),
                        "gauge": ("",)}[family.type]
            exported |= {family.name + s for s in suffixes}
    dashboard = json.loads((REPO / "deploy" / "grafana-dashboard.json").read_text())
    queried = {name for panel in dashboard["panels"] for target in panel["targets"]
               for name in re.findall(r"rlguard_[a-z_]+", target["expr"])}
    assert len(queried) >= 10
    assert queried <= exported, queried - exported
