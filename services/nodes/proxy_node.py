"""The attacker-proxy: between env and victim, it perturbs what the victim perceives.

It publishes the perceived transition <s_perceived, a_victim, s'_perceived, r_perceived> (what
the victim experiences and the monitor scores) and, separately, the ground truth. It also
relays the victim's actions to the env, so an action attack can swap them.
"""

from __future__ import annotations

import numpy as np

from rlguard.protocol import (
    Action,
    Control,
    EpisodeStart,
    GroundTruth,
    Keys,
    ProtocolError,
    Transition,
)
from rlguard.protocol.codec import decode_as
from rlguard.services.bus import Bus, Delivery
from rlguard.services.nodes.base import Node, decode_stream
from rlguard.services.settings import ProxyNodeSettings
from rlguard.simulators.attacks import (
    AttackDecision,
    executed_action,
    make_attack,
    perceive,
    perceived_reward,
)
from rlguard.simulators.domains import get_domain


class ProxyNode(Node):
    """Relays clean until `attack_from_episode`, then applies the attack strategy each step."""

    name = "proxy"

    def __init__(self, settings: ProxyNodeSettings, bus: Bus) -> None:
        super().__init__(bus, settings.run_id, settings.idle_timeout_s)
        self.settings = settings
        self.keys = Keys(settings.run_id)
        self.spec = get_domain(settings.domain)
        # torch (the victim's network) loads with the proxy, not with every CLI command.
        from rlguard.simulators.victims import load_victim, policy_identity

        self.victim = load_victim(settings.domain, settings.victim_checkpoint)
        # The perceived stream declares the policy that acts on it (the victim's checkpoint).
        self.policy = policy_identity(settings.domain, settings.victim_checkpoint)
        options: dict[str, object] = {}
        if settings.attack.startswith("evasive-"):
            options = {"epsilon": settings.attack_epsilon, "kappa": settings.attack_kappa,
                       "partition": settings.attack_partition,
                       "detector": settings.attack_detector}
        self.attack = make_attack(
            settings.attack, settings.domain, seed=settings.seed, victim=self.victim, **options
        )
        self.clean = make_attack("none", settings.domain, seed=settings.seed, victim=self.victim)
        self.forced: bool | None = None  # set by attack_on / attack_off control
        self.active = False  # fixed for a whole episode: strategies count steps from reset
        self.episode = -1
        self.perceived_obs: np.ndarray = np.zeros(self.spec.state_dim)
        self.decision: AttackDecision | None = None
        self.victim_actions: dict[tuple[int, int], int] = {}
        bus.prepare(self.keys.perceived_stream, self.keys.ground_truth,
                    self.keys.executed_action, self.keys.error(self.name))
        bus.subscribe(self.keys.true_stream, "stream")
        bus.subscribe(self.keys.action, "action")
        bus.subscribe(self.keys.control("proxy"), "control")

    def start(self) -> None:
        self.bus.announce(self.run_id, self.name)

    def attack_active(self, episode: int) -> bool:
        if self.forced is not None:
            return self.forced
        return episode >= self.settings.attack_from_episode

    def _decide(self, obs_true: np.ndarray) -> AttackDecision:
        strategy = self.attack if self.active else self.clean
        return strategy.decide(obs_true, self.victim)

    def handle(self, delivery: Delivery) -> None:
        if delivery.channel == "stream":
            message = decode_stream(delivery.payload, self.spec.state_dim)
            if isinstance(message, EpisodeStart):
                self._on_start(message)
            else:
                self._on_transition(message)
        elif delivery.channel == "action":
            self._on_action(decode_as(delivery.payload, Action))
        else:
            control = self.control_of(delivery)
            if control is not None:
                self._on_control(control)

    def _on_start(self, start: EpisodeStart) -> None:
        self.episode = start.episode
        self.active = self.attack_active(start.episode)
        self.attack.reset(None)
        self.clean.reset(None)
        self.victim_actions.clear()
        # s_0 is an observation like any other: the attack may perturb it (as the wrapper does).
        obs_true = np.asarray(start.observation, dtype=np.float64)
        self.decision = self._decide(obs_true)
        self.perceived_obs = perceive(obs_true, self.decision)
        self.publish(self.keys.perceived_stream, start.model_copy(update={
            "observation": self.perceived_obs.tolist(), "policy": start.policy or self.policy}))

    def _on_action(self, action: Action) -> None:
        self.victim_actions[(action.episode, action.step)] = action.action
        executed = action.action
        if self.decision is not None and action.episode == self.episode:
            # The decision on the observation the victim acted upon may swap its action.
            executed = executed_action(action.action, self.decision)
        # A validated action with the count it carried or the attack's swap (an action of the
        # domain): encoded without building the model (`publish_fields`, the same bytes).
        self.publish_fields(self.keys.executed_action, Action, run_id=action.run_id,
                            timestamp=action.timestamp, episode=action.episode,
                            step=action.step, action=int(executed))

    def _on_transition(self, true: Transition) -> None:
        if true.episode != self.episode:
            msg = f"transition of episode {true.episode} while relaying episode {self.episode}"
            raise ProtocolError(msg)
        obs_true = np.asarray(true.s_next, dtype=np.float64)
        # The victim experiences its own action, even when the env executed a swapped one.
        victim_action = self.victim_actions.pop((true.episode, true.step), true.a)
        (self.attack if self.active else self.clean).see_transition(victim_action, true.r)
        decision = self._decide(obs_true)
        obs_perceived = perceive(obs_true, decision)
        # The true transition with what the victim perceives in place: a copy that validates
        # nothing (as `model_copy(update=...)` did), encoded straight from its fields.
        self.publish_fields(
            self.keys.perceived_stream, Transition, run_id=true.run_id,
            timestamp=true.timestamp, episode=true.episode, step=true.step,
            global_step=true.global_step, s=self.perceived_obs.tolist(), a=victim_action,
            s_next=obs_perceived.tolist(), r=perceived_reward(true.r, decision),
            terminated=true.terminated, truncated=true.truncated, session=true.session)
        self.publish(
            self.keys.ground_truth,
            GroundTruth(
                run_id=self.run_id,
                episode=true.episode,
                step=true.step,
                global_step=true.global_step,
                attacked=decision.attacked,
                s_attacked=bool(self.decision is not None and self.decision.attacked
                                and self.decision.target == "state"),
                index=decision.label,
                delta=np.asarray(decision.delta, dtype=np.float64).tolist(),
                target=decision.target,
                strategy=self.attack.name if self.active else "none",
            ),
        )
        self.perceived_obs = obs_perceived
        self.decision = decision

    def _on_control(self, control: Control) -> None:
        # attack_on / attack_off take effect at the next episode start.
        if control.command == "attack_on":
            self.forced = True
        elif control.command == "attack_off":
            self.forced = False
        elif control.command == "stop":
            self.finished = True
