"""The settings objects, one per node: the only place configuration is defined and checked."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, get_args

from pydantic import BaseModel, ConfigDict, Field

from protocol.messages import RunId

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
Endpoint = Annotated[str, Field(pattern=r"^(tcp|udp|tls|quic|unixsock-stream)/.+$")]
PositiveSeconds = Annotated[float, Field(gt=0, le=3600)]
#: The monitor's alarm rules: `calibrated` (one global threshold set on clean episodes), `paper`
#: (eq. 6), `mean-std` (beta_j + 3 std_j), or a sequential detector over the distance stream.
MonitorRule = Literal["calibrated", "paper", "mean-std", "cusum", "page-hinkley"]
MONITOR_RULES: tuple[str, ...] = get_args(MonitorRule)


class _Settings(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid")


class BusSettings(_Settings):
    """How a node joins the zenoh bus: explicit endpoints, no multicast scouting.

    Nodes are clients of one router (the demo hub, or `rlguard router`): the router knows every
    subscription, so a node that has seen its peers alive cannot publish into a void.
    """

    mode: Literal["peer", "client", "router"] = "client"
    listen: list[Endpoint] = Field(default_factory=list)
    connect: list[Endpoint] = Field(default_factory=lambda: [DEFAULT_ENDPOINT])
    multicast_scouting: bool = False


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


class MonitorNodeSettings(_NodeSettings):
    """The detector: scores every perceived transition, publishes scores and alarms."""

    #: The run to watch, or `*` for every run on the bus.
    run_id: RunId | Literal["*"] = "*"
    partition: Path
    #: Sequential detectors restart at every episode.
    rule: MonitorRule = "calibrated"
    idle_timeout_s: PositiveSeconds = 3600.0


class GuardSettings(_Settings):
    """A live agent guarded by the monitor (`services.client.Guard`, `MonitoredEnv`)."""

    run_id: RunId = "run-0"
    bus: BusSettings = Field(default_factory=BusSettings)
    #: Seconds to wait for the monitor's liveliness and subscription when the guard opens.
    await_monitor_s: PositiveSeconds = 30.0
    #: Seconds a gated step waits for its score before the monitor counts as lost.
    score_timeout_s: PositiveSeconds = 5.0
    #: A lost monitor (no score in time, or its liveliness token gone): end the episode
    #: (`halt`) or go on unguarded (`continue`), flagged in the step's info either way.
    on_monitor_loss: Literal["halt", "continue"] = "halt"


class DemoSettings(_Settings):
    """The end-to-end demo: all nodes on loopback, clean episodes, then the attack."""

    domain: str = "cartpole"
    attack: str = "uniform"
    clean_episodes: Annotated[int, Field(ge=1, le=1000)] = 5
    attack_episodes: Annotated[int, Field(ge=1, le=1000)] = 3
    seed: int = 0
    rule: MonitorRule = "calibrated"
    #: A fitted partition; None takes the one shipped for the domain.
    partition: Path | None = None
    run_id: RunId = "demo"
    #: 0 picks a free port on 127.0.0.1.
    port: Annotated[int, Field(ge=0, le=65535)] = 0
    timeout_s: PositiveSeconds = 120.0
