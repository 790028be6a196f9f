"""The settings objects, one per node: the only place configuration is defined and checked."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

from protocol.messages import RunId

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
Endpoint = Annotated[str, Field(pattern=r"^(tcp|udp|tls|quic|unixsock-stream)/.+$")]
PositiveSeconds = Annotated[float, Field(gt=0, le=3600)]


def _detector_name(name: str | None) -> str | None:
    """A detector `<score>/<rule>` from the registries (`monitor.detector`), or None."""
    if name is None:
        return None
    from monitor.detector import DetectorSpec
    from monitor.errors import MonitorError

    try:
        return DetectorSpec.parse(name).name
    except MonitorError as exc:
        raise ValueError(str(exc)) from exc


#: A detector named `<score>/<rule>`; None serves the one the partition deploys.
DetectorName = Annotated[str | None, AfterValidator(_detector_name)]


class _Settings(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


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


class _NodeSettings(_Settings):
    run_id: RunId = "run-0"
    bus: BusSettings = Field(default_factory=BusSettings)
    #: A node with no work for this long ends by itself (a live node sets it large).
    idle_timeout_s: PositiveSeconds = 60.0


class EnvNodeSettings(_NodeSettings):
    """The simulator: steps the domain on the victim's actions and publishes true transitions."""

    domain: str = "cartpole"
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

    domain: str = "cartpole"
    attack: str = "uniform"
    seed: int = 0
    #: Episodes before this index are relayed clean; from it on the attack is active.
    attack_from_episode: Annotated[int, Field(ge=0)] = 0
    victim_checkpoint: Path | None = None


class VictimNodeSettings(_NodeSettings):
    """The trained agent: acts on perceived observations, stops on an alarm."""

    domain: str = "cartpole"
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
    #: The partition whose verdicts are trusted; None: the first monitor seen alive pins it.
    expected_partition_id: Annotated[str, Field(pattern=r"^[0-9a-f]{12}$")] | None = None


class MonitorNodeSettings(_NodeSettings):
    """The detector: scores every perceived transition, publishes scores and alarms."""

    #: The run to watch, or `*` for every run on the bus.
    run_id: RunId | Literal["*"] = "*"
    partition: Path
    #: Evidence restarts at every episode.
    detector: DetectorName = None
    #: Runs whose detector state is kept at once (least recently active forgotten first).
    max_runs: Annotated[int, Field(ge=1, le=1_000_000)] = 4096
    idle_timeout_s: PositiveSeconds = 3600.0
    #: Share the runs of the wildcard with the other sharing monitors alive (liveliness): each
    #: run is scored by one of them (rendezvous hashing on the run id), and moves when it dies.
    share_runs: bool = False

    @model_validator(mode="after")
    def _shares_a_wildcard(self) -> MonitorNodeSettings:
        if self.share_runs and self.run_id != "*":
            raise ValueError("share_runs needs the wildcard run id '*'")
        return self


class DemoSettings(_Settings):
    """The end-to-end demo: all nodes on loopback, clean episodes, then the attack.

    The default is a hard case: Acrobot's uniform attack moves no transition far from the
    clean centroids, only off the clean manifold.
    """

    domain: str = "acrobot"
    attack: str = "uniform"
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
