"""The settings objects, one per node: the only place configuration is defined and checked.

Every node's settings are a `pydantic-settings` model read, highest priority first, from:
explicit values (the CLI's flags), environment variables `RLGUARD_<FIELD>` (nested with `__`,
e.g. `RLGUARD_BUS__CONNECT='["tcp/10.0.0.1:7447"]'`), and a TOML file (`--config FILE`,
through `load_settings`). In the file, top-level keys are shared by every node that has the
field, and a table named after the node (`[env]`, `[proxy]`, `[victim]`, `[monitor]`,
`[demo]`, `[agent]`) holds that node's own values:

    run_id = "lab-1"
    domain = "acrobot"
    [bus]
    connect = ["tcp/10.0.0.1:7447"]
    [monitor]
    partition = "monitor/partitions/acrobot.npz"
    detector = "mahalanobis/cusum-1"
"""

from __future__ import annotations

import tomllib
from collections.abc import Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal, TypeVar

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator
from pydantic.fields import FieldInfo
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

from rlguard.protocol.errors import RlguardError
from rlguard.protocol.messages import MemberId, PolicyId, RunId

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
Endpoint = Annotated[str, Field(pattern=r"^(tcp|udp|tls|quic|unixsock-stream)/.+$")]
PositiveSeconds = Annotated[float, Field(gt=0, le=3600)]
ENV_PREFIX = "RLGUARD_"


class ConfigFileError(RlguardError):
    """A `--config` file that cannot be read, or that names a setting no node has."""


def _known_domain(name: str) -> str:
    from rlguard.simulators.domains import DOMAINS

    if name not in DOMAINS:
        msg = f"unknown domain {name!r}; known: {', '.join(sorted(DOMAINS))}"
        raise ValueError(msg)
    return name


def _known_attack(name: str) -> str:
    from rlguard.simulators.attacks import ATTACK_NAMES

    if name not in ATTACK_NAMES:
        msg = f"unknown attack {name!r}; known: {', '.join(ATTACK_NAMES)}"
        raise ValueError(msg)
    return name


def _detector_name(name: str | None) -> str | None:
    """A detector `<score>/<rule>` from the registries (`rlguard.monitor.detector`), or None."""
    if name is None:
        return None
    from rlguard.monitor.detector import DetectorSpec
    from rlguard.monitor.errors import MonitorError

    try:
        return DetectorSpec.parse(name).name
    except MonitorError as exc:
        raise ValueError(str(exc)) from exc


#: A detector named `<score>/<rule>`; None serves the one the partition deploys.
DetectorName = Annotated[str | None, AfterValidator(_detector_name)]


#: A domain of `simulators.domains`, an attack of `simulators.attacks` (their registries).
DomainName = Annotated[str, AfterValidator(_known_domain)]
AttackName = Annotated[str, AfterValidator(_known_attack)]


class _Settings(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


_CONFIG_FILE: ContextVar[Path | None] = ContextVar("rlguard_config_file", default=None)


class _TomlFile(PydanticBaseSettingsSource):
    """The `--config` TOML file: shared top-level keys, then the node's own table."""

    def __init__(self, settings_cls: type[BaseSettings], path: Path | None) -> None:
        super().__init__(settings_cls)
        self.path = path

    def get_field_value(self, field: FieldInfo, field_name: str) -> tuple[Any, str, bool]:
        return None, field_name, False  # the whole file is read in __call__

    def __call__(self) -> dict[str, Any]:
        if self.path is None:
            return {}
        try:
            with self.path.open("rb") as f:
                data = tomllib.load(f)
        except (OSError, tomllib.TOMLDecodeError) as exc:
            msg = f"config file {self.path}: {exc}"
            raise ConfigFileError(msg) from exc
        sections = {cls.section for cls in _SETTINGS_CLASSES}
        known = {name for cls in _SETTINGS_CLASSES for name in cls.model_fields}
        unknown = sorted(set(data) - sections - known)
        if unknown:
            msg = f"config file {self.path}: no node has the setting(s) {unknown}"
            raise ConfigFileError(msg)
        fields = self.settings_cls.model_fields
        values = {k: v for k, v in data.items() if k in fields and k not in sections}
        own = data.get(getattr(self.settings_cls, "section", ""), {})
        if not isinstance(own, dict):
            msg = f"config file {self.path}: [{self.settings_cls.section}] must be a table"  # type: ignore[attr-defined]
            raise ConfigFileError(msg)
        for key, value in own.items():
            if isinstance(value, dict) and isinstance(values.get(key), dict):
                values[key] = {**values[key], **value}
            else:
                values[key] = value
        return values


class _LayeredSettings(BaseSettings):
    """Explicit values, then `RLGUARD_...` environment variables, then the `--config` file."""

    model_config = SettingsConfigDict(frozen=True, extra="forbid", env_prefix=ENV_PREFIX,
                                      env_nested_delimiter="__", env_ignore_empty=True)
    #: The table of this node's own values in a config file.
    section: ClassVar[str]

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return init_settings, env_settings, _TomlFile(settings_cls, _CONFIG_FILE.get())


_S = TypeVar("_S", bound=_LayeredSettings)


@contextmanager
def _config_file(path: Path | None) -> Iterator[None]:
    token = _CONFIG_FILE.set(path)
    try:
        yield
    finally:
        _CONFIG_FILE.reset(token)


def load_settings(cls: type[_S], config: Path | None = None, **overrides: Any) -> _S:
    """`cls` from `overrides` (e.g. CLI flags), the environment and the `config` TOML file."""
    with _config_file(config):
        return cls(**overrides)


#: `dev`: no authentication (loopback only). `secure`: the session authenticates (usrpwd and/or
#: mTLS) to a router whose access control decides what each identity may put.
BusProfile = Literal["dev", "secure"]


class BusSettings(_Settings):
    """How a node joins the zenoh bus: explicit endpoints, no multicast scouting.

    Nodes are clients of one router (the demo hub, or `rlguard router`): the router knows every
    subscription, so a node that has seen its peers alive cannot publish into a void.
    A `zenoh_config` file (json5, also readable by `zenohd -c`) is the base; the fields here are
    merged over it.
    """

    mode: Literal["peer", "client", "router"] = "client"
    listen: list[Endpoint] = Field(default_factory=list)
    connect: list[Endpoint] = Field(default_factory=lambda: [DEFAULT_ENDPOINT])
    multicast_scouting: bool = False
    profile: BusProfile = "dev"
    zenoh_config: Path | None = None
    #: usrpwd credentials: the user name is the identity the router's access control sees.
    username: Annotated[str, Field(min_length=1, max_length=64)] | None = None
    password_file: Path | None = None
    #: A router's usrpwd dictionary (`user:password` lines), over the config file's.
    usrpwd_dictionary: Path | None = None
    #: mTLS on `tls/` endpoints: the certificate's common name is the identity.
    tls_root_ca: Path | None = None
    tls_certificate: Path | None = None
    tls_private_key: Path | None = None
    #: The session's lease: a frozen process (socket still open) is declared gone after about
    #: 3/4 of it, and its liveliness tokens with it.
    lease_ms: Annotated[int, Field(ge=100, le=60_000)] = 500
    #: How long a client waits for its router at start-up, retrying; bounded, then it fails.
    connect_timeout_s: Annotated[float, Field(ge=0, le=3600)] = 30.0
    retry_period_ms: Annotated[int, Field(ge=10, le=60_000)] = 200
    #: Samples each stream publisher keeps so subscribers recover what a router outage lost.
    stream_cache_samples: Annotated[int, Field(ge=1, le=1_000_000)] = 4096

    @model_validator(mode="after")
    def _profile_has_credentials(self) -> BusSettings:
        tls = (self.tls_root_ca, self.tls_certificate, self.tls_private_key)
        if any(tls) and not all(tls):
            msg = "mTLS needs tls_root_ca, tls_certificate and tls_private_key together"
            raise ValueError(msg)
        if (self.username is None) != (self.password_file is None):
            msg = "usrpwd needs both username and password_file"
            raise ValueError(msg)
        if self.profile == "secure" and self.mode != "router" and not (
                self.username or all(tls)):
            msg = "the secure profile needs credentials: username + password_file, or mTLS files"
            raise ValueError(msg)
        if self.profile == "secure" and self.mode == "router" and self.zenoh_config is None:
            msg = "a secure router needs its zenoh_config (access control, users, certificates)"
            raise ValueError(msg)
        return self


class _NodeSettings(_LayeredSettings):
    run_id: RunId = "run-0"
    bus: BusSettings = Field(default_factory=BusSettings)
    #: A node with no work for this long ends by itself (a live node sets it large).
    idle_timeout_s: PositiveSeconds = 60.0


class _MeasuredNodeSettings(_NodeSettings):
    """A node that can serve Prometheus metrics (`rlguard.services.metrics`)."""

    #: Serve /metrics on this port (0: any free port, logged); None: no metrics server.
    metrics_port: Annotated[int, Field(ge=0, le=65535)] | None = None
    #: The address the metrics server binds (0.0.0.0 in a container, for Prometheus to scrape).
    metrics_address: Annotated[str, Field(min_length=1, max_length=255)] = "127.0.0.1"


class EnvNodeSettings(_NodeSettings):
    """The simulator: steps the domain on the victim's actions and publishes true transitions."""

    section = "env"
    domain: DomainName = "cartpole"
    episodes: Annotated[int, Field(ge=1, le=100_000)] = 10
    seed: int = 0
    #: Nodes whose liveliness must be seen before the first episode starts.
    await_nodes: list[Literal["proxy", "victim", "monitor"]] = Field(
        default_factory=lambda: ["proxy", "victim"]
    )
    await_timeout_s: PositiveSeconds = 30.0
    #: Seconds without an action before the env gives up on the episode (counted as an error).
    action_timeout_s: PositiveSeconds = 10.0


class ProxyNodeSettings(_NodeSettings):
    """The attacker-proxy: perturbs what the victim perceives, publishes perceived transitions."""

    section = "proxy"
    domain: DomainName = "cartpole"
    attack: AttackName = "uniform"
    seed: int = 0
    #: Episodes before this index are relayed clean; from it on the attack is active.
    attack_from_episode: Annotated[int, Field(ge=0)] = 0
    victim_checkpoint: Path | None = None
    #: Adaptive (evasive-*) attacks only: the budget in clean std, the stealth margin (statistic
    #: <= kappa x threshold), the partition and detector they evade (None: the shipped
    #: `<domain>.npz` and its deployed detector). Checked when the attack is built.
    attack_epsilon: Annotated[float, Field(gt=0, le=5)] = 0.1
    attack_kappa: Annotated[float, Field(gt=0, le=1)] = 0.9
    attack_partition: Path | None = None
    attack_detector: DetectorName = None


class VictimNodeSettings(_MeasuredNodeSettings):
    """The trained agent: acts on perceived observations, stops on an alarm."""

    section = "victim"
    domain: DomainName = "cartpole"
    checkpoint: Path | None = None
    #: Wait for the monitor's score of each transition before acting on it (monitor in the loop).
    gate_on_monitor: bool = True
    monitor_timeout_s: PositiveSeconds = 5.0
    #: What to do when the monitor's score does not come in time.
    on_monitor_timeout: Literal["halt", "act"] = "halt"
    #: What to do while no monitor (of the expected partition) is alive for the run: `halt`
    #: suspends the agent (and pauses the env) until one is back; `continue` acts unguarded and
    #: says so loudly once per episode.
    on_monitor_loss: Literal["halt", "continue"] = "halt"
    #: What an alarm does: `halt` the episode; `recover`: act on a reconstructed observation
    #: while the monitor flags the stream (needs `partition`, the monitor's file, for its
    #: forward model; halts where the reconstruction is not safe); `continue`: act on the
    #: observation regardless (an experiment's baseline, logged).
    on_alarm: Literal["halt", "recover", "continue"] = "halt"
    #: The monitor's partition file, whose forward model reconstructs (`on_alarm=recover`).
    partition: Path | None = None
    #: Ungated (`gate_on_monitor` false): actions taken before their verdict, at most; the
    #: next one waits for a verdict (a frozen monitor costs at most this many).
    max_unscored: Annotated[int, Field(ge=1, le=1024)] = 16
    #: An alarm stamped longer ago than this (or before the node started) is stale: ignored.
    alarm_max_age_s: PositiveSeconds = 5.0
    #: The partition whose verdicts are trusted; None: the first monitor seen alive pins it.
    expected_partition_id: Annotated[str, Field(pattern=r"^[0-9a-f]{12}$")] | None = None


    @model_validator(mode="after")
    def _recovery_has_a_model(self) -> VictimNodeSettings:
        if self.on_alarm == "recover" and self.partition is None:
            raise ValueError("on_alarm recover needs partition: the monitor's partition file")
        if self.on_alarm == "recover" and not self.gate_on_monitor:
            raise ValueError("on_alarm recover needs gate_on_monitor: it acts on each verdict")
        return self


class MonitorNodeSettings(_MeasuredNodeSettings):
    """The detector: scores every perceived transition, publishes scores and alarms."""

    section = "monitor"
    #: The run to watch, or `*` for every run on the bus.
    run_id: RunId | Literal["*"] = "*"
    partition: Path
    #: Evidence restarts at every episode.
    detector: DetectorName = None
    #: Runs whose detector state is kept at once; a new run takes the place of one idle for
    #: `run_idle_s` only, and is refused (reported) while all are active.
    max_runs: Annotated[int, Field(ge=1, le=1_000_000)] = 4096
    #: Streams (lane, session) a run keeps at once, bounded as the runs are.
    max_lanes: Annotated[int, Field(ge=1, le=65_536)] = 256
    #: A run (or stream) without input for this long is idle: its publishers are released,
    #: and a new one may take its place.
    run_idle_s: PositiveSeconds = 60.0
    #: A wildcard monitor's run without input for this long releases its score and alarm
    #: publishers (their caches and 10 Hz heartbeats: junk run ids must not cost CPU for
    #: `run_idle_s`), declared again at its next transition; its evidence stays. A router
    #: outage longer than this loses the recovery of that run's last score.
    publisher_idle_s: PositiveSeconds = 10.0
    #: A wildcard monitor sends a new run's first scores and alarms as plain puts and declares
    #: the run's (cached, heartbeating) publishers once it has scored this many of its rows: a
    #: flood of one-transition run ids then declares nothing (each declaration costs the router
    #: and every wildcard subscriber work that grows with the publishers declared). A router
    #: outage within a run's first rows loses those verdicts (the client's fail-safe applies).
    publisher_after_rows: Annotated[int, Field(ge=0, le=1_000_000)] = 8
    idle_timeout_s: PositiveSeconds = 3600.0
    #: Share the runs of the wildcard with the other members of `pool` alive (liveliness):
    #: each run is scored by one of them (rendezvous hashing on the run id); when it dies, or
    #: a member joins, the run is handed over with its evidence at the first step not scored.
    share_runs: bool = False
    #: The pool's name: members of one pool share runs (one partition per pool).
    pool: MemberId = "default"
    #: This member's id in the pool. Give it (one per monitor, kept across restarts) so a
    #: restarted monitor takes back only its own runs; None draws a random one at start.
    member_id: MemberId | None = None
    #: Publish a run's evidence (`RunState`) for a successor every this many scored messages.
    state_every: Annotated[int, Field(ge=1, le=10_000)] = 4
    #: Deliveries kept per run this member does not score, for taking the run over from the
    #: first step its owner did not score (its evidence at most `state_every` behind).
    handover_backlog: Annotated[int, Field(ge=8, le=1_000_000)] = 512

    @model_validator(mode="after")
    def _shares_a_wildcard(self) -> MonitorNodeSettings:
        if self.share_runs and self.run_id != "*":
            raise ValueError("share_runs needs the wildcard run id '*'")
        if self.handover_backlog <= 2 * self.state_every:
            raise ValueError("handover_backlog must exceed twice state_every")
        return self


class GuardSettings(_LayeredSettings):
    """A live agent guarded by the monitor (`rlguard.services.client.Guard`, `MonitoredEnv`)."""

    section = "agent"
    run_id: RunId = "run-0"
    bus: BusSettings = Field(default_factory=BusSettings)
    #: Seconds to wait for the monitor's liveliness and subscription when the guard opens
    #: (and, under on_monitor_loss="halt", for a lost monitor before a new episode).
    await_monitor_s: PositiveSeconds = 30.0
    #: Seconds a gated step waits for its score before the monitor counts as lost.
    score_timeout_s: PositiveSeconds = 5.0
    #: A lost monitor (no score in time, or its liveliness token gone): end the episode
    #: (`halt`) or go on unguarded (`continue`), flagged in the step's info either way.
    on_monitor_loss: Literal["halt", "continue"] = "halt"
    #: What an alarm does to a `MonitoredEnv` that does not say: end the episode (`truncate`),
    #: raise, warn, or act on a reconstruction while the stream is flagged (`recover`).
    on_alarm: Literal["truncate", "raise", "warn", "recover"] = "truncate"
    #: This agent's policy (a checkpoint's sha256, or a name you give each version), declared
    #: in every episode start: a monitor serving a partition fitted on other policies says so
    #: in the run's first score (`info["rlguard"]["warning"]`).
    policy: PolicyId | None = None


class DemoSettings(_LayeredSettings):
    """The end-to-end demo: all nodes on loopback, clean episodes, then the attack.

    The default is a hard case: Acrobot's uniform attack moves no transition far from the
    clean centroids, only off the clean manifold.
    """

    section = "demo"
    domain: DomainName = "acrobot"
    attack: AttackName = "uniform"
    clean_episodes: Annotated[int, Field(ge=1, le=1000)] = 5
    attack_episodes: Annotated[int, Field(ge=1, le=1000)] = 3
    seed: int = 0
    detector: DetectorName = None
    #: A fitted partition; None takes the one shipped for the domain.
    partition: Path | None = None
    run_id: RunId = "demo"
    #: 0 picks a free port on 127.0.0.1.
    port: Annotated[int, Field(ge=0, le=65535)] = 0
    timeout_s: PositiveSeconds = 120.0
    #: The env, proxy and victim in one process on one session (`rlguard node colocated`):
    #: of a gated step's five hops only the monitor's two cross the router. False: each node
    #: its own process, every hop through the router.
    colocate: bool = True


_SETTINGS_CLASSES: tuple[type[_LayeredSettings], ...] = (
    EnvNodeSettings, ProxyNodeSettings, VictimNodeSettings, MonitorNodeSettings, GuardSettings,
    DemoSettings,
)
