"""docker-compose.yml cannot run here (no engine): check that what it runs is valid and secure.

The default file is the secure profile: every node command parses as an `rlguard` invocation
under its own identity of `rlguard acl`, each service mounts its own secrets folder alone, no
container runs as root, the host publishes loopback only; the router is the official zenoh
image at the installed package's version, and the config `rlguard acl` writes for it opens a
(Python) router that admits each node's mounted credentials and no one without. The open
profile is the explicit `docker-compose.dev.yml` override.
"""

from __future__ import annotations

import importlib.metadata
import json
import re
import shlex
import stat
from pathlib import Path, PurePosixPath

import pytest
import yaml

from rlguard.services.bus import Bus
from rlguard.services.cli import build_parser
from rlguard.services.commands.acl import make_deployment
from rlguard.services.commands.node import bus_settings
from rlguard.services.demo import free_port
from rlguard.services.settings import BusSettings

REPO = Path(__file__).resolve().parents[2]
NODES = ("monitor", "proxy", "victim", "env")
#: The identity each service runs as (`rlguard acl --runs run-0`).
IDENTITY = {"monitor": "monitor", "proxy": "run-0.proxy", "victim": "run-0.victim",
            "env": "run-0.env"}
#: How the compose header makes the secrets: parsed, not copied, so the two cannot drift.
ACL_COMMAND = re.compile(r"#\s+rlguard (acl .*)")


class _Loader(yaml.SafeLoader):
    """Compose's `!reset` (an override that empties a list) as the value it resets to."""


_Loader.add_constructor("!reset", lambda loader, node: loader.construct_sequence(node))


def _compose(*files: str) -> dict:  # type: ignore[type-arg]
    """The files merged as compose merges services: later keys replace earlier ones."""
    merged: dict = {}  # type: ignore[type-arg]
    for name in files:
        text = (REPO / name).read_text()
        for service, spec in yaml.load(text, Loader=_Loader)["services"].items():
            merged.setdefault(service, {}).update(spec)
    return merged


def _host_path(service: dict, container_path: str, host_root: Path) -> Path:  # type: ignore[type-arg]
    """Where a container path of `service` comes from on the host (its volume mounts)."""
    target = PurePosixPath(service.get("working_dir", "/")) / container_path
    for volume in service["volumes"]:
        source, mount, *_ = volume.split(":")
        if target.is_relative_to(mount):
            root = REPO if not source.startswith("./secrets") else host_root
            base = root / source.removeprefix("./secrets/").removeprefix("./")
            return base / target.relative_to(mount)
    msg = f"{container_path} is not mounted"
    raise AssertionError(msg)


def _deployment(tmp_path: Path) -> Path:
    """The secrets as the compose header says to make them (`rlguard acl ...`)."""
    (line,) = ACL_COMMAND.findall((REPO / "docker-compose.yml").read_text())
    args = build_parser().parse_args(shlex.split(line))
    assert args.out == Path("secrets") and args.runs == "run-0"
    args.out = tmp_path / "secrets"
    assert args.func(args) == 0
    return args.out


def test_every_compose_command_parses_under_its_own_identity() -> None:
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
        assert args.profile == "secure" and args.username == IDENTITY[name], name
        assert args.password_file == Path("/secrets/password"), name
        # Its own secrets folder, read-only, and nothing else of ./secrets.
        assert service["volumes"] == [f"./secrets/{IDENTITY[name]}:/secrets:ro"], name
        if name != "env":  # the env is the job itself: the others are awaited healthy
            check = service["healthcheck"]["test"]
            assert check[:2] == ["CMD", "rlguard"]
            checked = parser.parse_args(check[2:])
            assert checked.nodes == name
            assert (checked.username, checked.password_file) == (args.username,
                                                                 args.password_file)
    env = services["env"]
    assert env["command"][env["command"].index("--await") + 1] == "proxy,victim,monitor"
    assert all(env["depends_on"][n]["condition"] == "service_healthy"
               for n in ("router", "monitor", "proxy", "victim"))
    assert all(services[n]["depends_on"]["router"]["condition"] == "service_healthy"
               for n in NODES)
    assert services["router"]["restart"] == services["monitor"]["restart"] == "unless-stopped"
    assert services["router"]["volumes"] == ["./secrets/router:/cfg/secrets:ro"]


def test_no_container_runs_as_root_and_the_host_publishes_loopback_only() -> None:
    for files in (("docker-compose.yml",), ("docker-compose.yml", "docker-compose.dev.yml")):
        for name, service in _compose(*files).items():
            # The owner of ./secrets (RLGUARD_UID), by default the image's non-root uid.
            user = re.fullmatch(r"\$\{RLGUARD_UID:-(\d+)\}:\$\{RLGUARD_GID:-(\d+)\}",
                                str(service.get("user", "")))
            assert user is not None and int(user[1]) != 0 and int(user[2]) != 0, name
            for port in service.get("ports", []):
                assert port.startswith("127.0.0.1:"), (name, port)
    users = re.findall(r"^USER\s+(\S+)", (REPO / "Dockerfile").read_text(), re.MULTILINE)
    assert users and users[-1].split(":")[0] not in ("0", "root")


def test_router_is_the_official_image_at_the_package_version() -> None:
    router = _compose("docker-compose.yml")["router"]
    image, tag = router["image"].split(":")
    assert image == "eclipse/zenoh"
    assert tag == importlib.metadata.version("eclipse-zenoh")
    assert router["command"][0] == "-c"
    assert "7447" in shlex.join(router["healthcheck"]["test"])


def test_secrets_are_0600_in_0700_folders(tmp_path: Path) -> None:
    out = _deployment(tmp_path)
    folders = [out, *(p for p in out.rglob("*") if p.is_dir())]
    files = [p for p in out.rglob("*") if p.is_file()]
    assert len(folders) >= 1 + 1 + 7  # router and the 7 identities
    assert all(stat.S_IMODE(p.stat().st_mode) == 0o700 for p in folders)
    assert files and all(stat.S_IMODE(p.stat().st_mode) == 0o600 for p in files)
    assert not [p for p in files if p.name.endswith(".tmp")]  # written atomically, renamed


def _open_router(config: Path, **extra: object) -> tuple[Bus, str]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"  # loopback only, over the container's address
    return Bus(BusSettings(mode="router", zenoh_config=config, listen=[endpoint], connect=[],
                           **extra)), endpoint


def test_the_router_accepts_each_nodes_mounted_credentials_and_no_one_without(
        tmp_path: Path) -> None:
    """The config `rlguard acl` wrote, as the router mounts it, and each node's credentials,
    as its service mounts them, work together; the config's paths are where they are mounted."""
    services = _compose("docker-compose.yml")
    out = _deployment(tmp_path)
    router = services["router"]
    config = _host_path(router, router["command"][1], out)
    assert config == out / "router" / "router.json5"
    written = json.loads(config.read_text().split("\n", 1)[1])
    assert written["listen"]["endpoints"] == ["tcp/0.0.0.0:7447"]  # the compose network's
    users_file = written["transport"]["auth"]["usrpwd"]["dictionary_file"]
    users = _host_path(router, users_file, out)
    assert users == out / "router" / "users.txt"
    bus, endpoint = _open_router(config, profile="secure", usrpwd_dictionary=users)
    parser = build_parser()
    with bus:
        for name in NODES:
            args = parser.parse_args(services[name]["command"])
            password = _host_path(services[name], str(args.password_file), out)
            args.connect, args.password_file, args.connect_timeout_s = [endpoint], password, 5
            with Bus(bus_settings(args)) as node:
                assert not node.session.is_closed()
        # Without credentials the same router turns a node away.
        with pytest.raises(Exception, match="cannot open"):
            Bus(BusSettings(connect=[endpoint], connect_timeout_s=1))


def test_the_open_profile_is_an_explicit_override(tmp_path: Path) -> None:
    services = _compose("docker-compose.yml", "docker-compose.dev.yml")
    router = services["router"]
    config = _host_path(router, router["command"][1], tmp_path)
    assert config == REPO / "config" / "router-dev.json5"
    parser = build_parser()
    for name in NODES:
        args = parser.parse_args(services[name]["command"])
        assert args.profile in (None, "dev") and args.username is None, name
        assert services[name]["volumes"] == [], name  # no secrets mounted
    bus, endpoint = _open_router(config)
    with bus, Bus(BusSettings(connect=[endpoint], connect_timeout_s=5)) as node:
        assert not node.session.is_closed()


def test_every_router_config_binds_loopback_unless_told_otherwise(tmp_path: Path) -> None:
    for name in ("router-dev.json5", "router-secure.json5"):
        text = (REPO / "config" / name).read_text()
        assert re.findall(r'endpoints: \[(.*?)\]', text) == ['"tcp/127.0.0.1:7447"'], name
    make_deployment(tmp_path / "d", ["run-0"])
    written = json.loads((tmp_path / "d" / "router" / "router.json5").read_text().split("\n", 1)[1])
    assert written["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]


def test_prometheus_scrapes_the_ports_the_nodes_serve_and_the_dashboard_reads_their_metrics(
) -> None:
    """deploy/prometheus.yml's targets are the compose nodes' --metrics-port (bound to all
    addresses, in a container), and every series the Grafana dashboard queries is exported."""
    import json
    import re

    from prometheus_client.registry import CollectorRegistry

    from rlguard.services.metrics import MonitorMetrics, VictimMetrics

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


def test_the_mesh_profile_adds_a_meshed_router_and_a_second_pool_member() -> None:
    """`--profile mesh` of the dev profile: router-2 connects to the first router; monitor-2
    joins monitor-1's pool (same partition, pool and detector, another member id) through
    router-2."""
    services = _compose("docker-compose.yml", "docker-compose.dev.yml")
    parser = build_parser()
    router2 = parser.parse_args(services["router-2"]["command"])
    assert router2.connect == ["tcp/router:7447"] and services["router-2"]["profiles"] == ["mesh"]
    one = parser.parse_args(services["monitor"]["command"])
    two = parser.parse_args(services["monitor-2"]["command"])
    assert two.connect == ["tcp/router-2:7447"] and services["monitor-2"]["profiles"] == ["mesh"]
    for args in (one, two):
        assert args.share_runs and args.run_id == "*"
    assert (one.partition, getattr(one, "pool", None)) == (two.partition,
                                                           getattr(two, "pool", None))
    assert one.member_id != two.member_id
