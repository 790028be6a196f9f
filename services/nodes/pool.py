"""A pool of monitors sharing a wildcard's runs, with handovers that lose and double nothing.

Each member declares its own liveliness token (`rlguard/*/alive/monitor/<partition>/<pool>/
<member>`); a run belongs to the member `protocol.pool.owner_of` names among those alive, the
one function victims and clients read too. Every member receives every run's stream and keeps,
for the runs it does not score, the deliveries since the owner's last published evidence.

- Evidence on the bus: the owner publishes each run's detector state (`RunState`: every lane's
  rule state, the last global step and session it includes) on `rlguard/<run>/monitor/state`
  every `state_every` scored messages; every member keeps the newest of each run, and answers
  queries on that key with the states of the runs it owns now.
- Failover: when the owner's token goes, its successor restores the newest state it holds and
  replays its backlog after that step: silently up to the last step it saw scored (the scores
  are the record of what was judged), published from the first step nobody scored.
- Joining (a new member, or one restarted with its `member_id`): the owner of each run that
  moves to it hands the run over (a `RunState` with `handover_to`, after the last step it
  scored) and scores it no more; the newcomer resumes from it, so it scores no history and no
  step twice. A run a member is about to own and has no evidence of waits for the member that
  would own it otherwise (it hands over what it has, or nothing); a bounded wait
  (`HANDOVER_WAIT_S`) takes the best evidence at hand if that never comes.
- Its router gone, a member is cut off, not alone: members that vanish then are not taken as
  dead; when its router is back it asks who is alive and waits for the handovers of its runs
  (the other side may have scored them meanwhile).
"""

from __future__ import annotations

import logging
import threading
import time
import uuid
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import zenoh

from rlguard.protocol import (
    EpisodeStart,
    Keys,
    ProtocolError,
    RlguardError,
    RunState,
    Score,
    ScoreBlock,
    Transition,
    TransitionBlock,
    decode,
)
from rlguard.protocol.codec import decode_as, encode
from rlguard.protocol.pool import owner_of, parse_monitor_token
from rlguard.services.bus import Bus, Delivery
from rlguard.services.nodes.capacity import BoundedTable, CapacityError
from rlguard.services.settings import MonitorNodeSettings

if TYPE_CHECKING:
    from rlguard.services.nodes.monitor_node import MonitorNode

log = logging.getLogger(__name__)
#: How long a member waits for a run's handover before taking it from the evidence at hand.
HANDOVER_WAIT_S = 2.0
Position = tuple[str | None, int]


@dataclass(frozen=True)
class _Kept:
    """A delivery kept for a takeover: (session, last global step) where it leaves the run."""

    session: str | None
    global_step: int
    payload: bytes
    start: bool = False

    def covered_by(self, positions: dict[str | None, int]) -> bool:
        """Whether evidence through `positions` (per session, its last global step) includes
        it (an episode start: its first transition)."""
        last = positions.get(self.session)
        return last is not None and self.global_step <= last


def position_of(message: Transition | TransitionBlock) -> Position:
    """(session, last global step) of a transition or a block: where it leaves the run."""
    if isinstance(message, TransitionBlock):
        return message.session, int(message.columns()["global_step"].max())
    return message.session, message.global_step


def positions_of(pairs: Iterable[tuple[str | None, int]]) -> dict[str | None, int]:
    """Per session, the last global step of its (lane, session) streams: a session's global
    steps count across its lanes, so the furthest stream is where the session is."""
    out: dict[str | None, int] = {}
    for session, global_step in pairs:
        if global_step >= 0 and global_step > out.get(session, -1):
            out[session] = global_step
    return out


def state_positions(state: RunState) -> dict[str | None, int]:
    return positions_of((lane["session"], lane["last_global_step"]) for lane in state.lanes)


def fresher(state: RunState, than: RunState) -> bool:
    """Whether `state` includes a step of some session that `than` does not (or `than` is of
    no step at all): by each session's own sequence, no clock."""
    old = state_positions(than)
    if not old:
        return True
    return any(step > old.get(session, -1) for session, step in state_positions(state).items())


class MonitorPool:
    """One member's view of its pool: who is alive, whose runs, and their evidence."""

    def __init__(self, node: MonitorNode, settings: MonitorNodeSettings, bus: Bus) -> None:
        self.node = node
        self.bus = bus
        self.name = settings.pool
        self.member = settings.member_id or uuid.uuid4().hex[:12]
        if settings.member_id is None:
            log.warning("monitor: pool member id %s drawn at random: a restart takes other runs "
                        "(give --member-id)", self.member)
        self.partition_id = node.partition.partition_id
        self.rule = node.detector.name
        self.state_every = settings.state_every
        self.max_runs = settings.max_runs
        self.backlog_size = settings.handover_backlog
        self.members = {self.member}
        #: The newest evidence heard per run from another member (periodic, or a handover).
        #: Bounded as the node's runs are (only idle entries make room): a flood of new run
        #: ids cannot erase what a successor of an active run needs.
        self.checkpoints: BoundedTable[str, RunState] = BoundedTable(
            settings.max_runs, settings.run_idle_s, "evidence of run")
        #: Deliveries of runs this member does not score now, with where each leaves the run
        #: (dropped once the owner's evidence covers them).
        self.backlog: BoundedTable[str, deque[_Kept]] = BoundedTable(
            settings.max_runs, settings.run_idle_s, "backlog of run")
        #: Runs whose evidence or backlog found no room here (every entry active).
        self.refused_runs = 0
        #: Runs this member owns but waits to be handed: run -> (member, deadline).
        self.awaiting: dict[str, tuple[str, float]] = {}
        #: Handovers sent since membership last changed: (run, to whom).
        self.offered: set[tuple[str, str]] = set()
        self.since_state: dict[str, int] = {}
        self.isolated = False
        #: When to ask again who is alive, after a rejoin (monotonic), if due.
        self._recheck_at: float | None = None
        self.handovers_sent = 0
        self.takeovers = 0
        self.replayed_silently = 0
        self.stale_handovers = 0
        #: The RunState bytes last published per run owned, for queries (zenoh's threads).
        self._published: dict[str, bytes] = {}
        self._lock = threading.Lock()
        any_run = Keys.any_run()
        self.token_key = any_run.monitor_member(self.partition_id, self.name, self.member)
        self.members_key = any_run.monitor_member(self.partition_id, self.name, "*")
        # Who is alive before watching: a liveliness query made just after declaring the
        # watch (with its history) was seen to answer nothing.
        self.members |= self._alive_members()
        bus.subscribe(any_run.run_state, "run_state")
        bus.subscribe(any_run.score, "pool_score")
        bus.watch_liveliness(any_run.alive_monitors, "members")

    # -- membership ---------------------------------------------------------------------------
    def start(self) -> None:
        """Say this member is alive (runs are dealt over the members already there)."""
        self.bus.declare_queryable(Keys.any_run().run_state, self._answer)
        self.bus.declare_token(self.token_key)
        log.info("monitor: member %s of pool %s (partition %s), %d member(s) alive",
                 self.member, self.name, self.partition_id, len(self.members))

    def _alive_members(self) -> set[str]:
        out = set()
        for key in self.bus.tokens(self.members_key):
            token = parse_monitor_token(key)
            if token.member is not None and token.member != self.member:
                out.add(token.member)
        return out

    def handles(self, delivery: Delivery) -> bool:
        """Take the pool's own deliveries (members, evidence, scores); False for the rest."""
        if delivery.channel == "members":
            token = parse_monitor_token(delivery.key)
            if token.pool != self.name or token.member in (None, self.member):
                return True  # a single monitor, another pool, or this member's own token
            if token.partition_id != self.partition_id:
                msg = (f"member {token.member} of pool {self.name} serves partition "
                       f"{token.partition_id}, this member {self.partition_id}: not shared")
                raise ProtocolError(msg)
            self._on_member(token.member, gone=delivery.gone)
            return True
        if delivery.channel == "run_state":
            self._on_state(decode_as(delivery.payload, RunState))
            return True
        if delivery.channel == "pool_score":
            self._on_score(delivery.payload)
            return True
        return False

    def _on_member(self, member: str, *, gone: bool) -> None:
        if gone and self.bus.connected_routers() == 0:
            # Our router is gone: the others vanish from here, they are not dead.
            if not self.isolated:
                log.warning("monitor %s: cut off from the bus; %s not taken as gone",
                            self.member, member)
                # Whatever we published since the link went reached nobody, and the others
                # score those steps again: our caches must not offer them after the heal.
                self.bus.release_all()
            self.isolated = True
            return
        before = set(self.members)
        if gone:
            self.members.discard(member)
        else:
            self.members.add(member)
        if self.members != before:
            self._membership_changed(before)

    def _rejoin(self) -> None:
        """Our router is back: who is alive now, and the handovers of runs scored meanwhile."""
        self.isolated = False
        before = set(self.members)
        # A liveliness query just after the link is back may not see every member yet (seen:
        # none), and taking the others as gone would re-score their runs from our backlog.
        # Nobody is taken as gone now; members still unseen HANDOVER_WAIT_S later are.
        self.members = before | {self.member} | self._alive_members()
        self._recheck_at = time.monotonic() + HANDOVER_WAIT_S
        log.info("monitor %s: back on the bus, %d member(s) alive", self.member,
                 len(self.members))
        # Everyone may have scored our runs while we were away: treat them all as joining.
        self._membership_changed(before - (self.members - {self.member}) | {self.member})
        # Waits begun before or while cut off start over: their handovers could not come.
        deadline = time.monotonic() + HANDOVER_WAIT_S
        for run_id, (member, _) in list(self.awaiting.items()):
            self.awaiting[run_id] = (member, deadline)

    def _membership_changed(self, before: set[str]) -> None:
        self.offered.clear()
        joined = self.members - before
        left = before - self.members
        now = time.monotonic()
        for run_id in list(self.awaiting):
            if self.awaiting[run_id][0] in left:
                self._take_over(run_id, self.checkpoints.get(run_id))
        for run_id in self._known_runs():
            owner = owner_of(run_id, self.members)
            was = owner_of(run_id, before)
            if owner != self.member:
                if self.node.holds(run_id) and owner in joined:
                    self._hand_over(run_id, owner)
                continue
            if was in left and not self.node.holds(run_id):
                self._take_over(run_id, self.checkpoints.get(run_id))
            elif self.node.holds(run_id) and run_id not in self.awaiting:
                second = owner_of(run_id, self.members - {self.member})
                if second in joined:  # it may hold newer evidence (a partition healed)
                    self.awaiting[run_id] = (second, now + HANDOVER_WAIT_S)
        log.info("monitor %s: pool %s: %d member(s) alive (joined %s, left %s)", self.member,
                 self.name, len(self.members), sorted(joined), sorted(left))

    def _known_runs(self) -> list[str]:
        return list(dict.fromkeys([*self.node.held_runs(), *(r for r, _ in self.backlog.items()),
                                   *(r for r, _ in self.checkpoints.items())]))

    # -- the stream ---------------------------------------------------------------------------
    def admit(self, run_id: str, payload: bytes) -> bool:
        """Whether the node scores this delivery now; if not it is kept for a takeover."""
        if self.isolated and self.bus.connected_routers() > 0:
            self._rejoin()
        owner = owner_of(run_id, self.members)
        if owner != self.member:
            self._keep(run_id, payload)
            if owner_of(run_id, self.members - {owner}) == self.member:
                self._hand_over(run_id, owner)  # what we have, or that we have nothing
            return False
        if run_id in self.awaiting:
            self._keep(run_id, payload)
            return False
        if self.node.holds(run_id):
            return True
        self._keep(run_id, payload)
        checkpoint = self.checkpoints.get(run_id)
        second = owner_of(run_id, self.members - {self.member})
        if (checkpoint is not None and checkpoint.handover_to == self.member) or second is None:
            self._take_over(run_id, checkpoint)
        else:
            self.awaiting[run_id] = (second, time.monotonic() + HANDOVER_WAIT_S)
        return False

    def _keep(self, run_id: str, payload: bytes) -> None:
        try:
            kept = self.backlog.admit(run_id, lambda: deque(maxlen=self.backlog_size))
        except CapacityError:
            self.refused_runs += 1  # no room: this member cannot take that run over
            return
        try:
            message = self.node.decode_for(run_id, payload)
        except RlguardError:
            kept.append(_Kept(None, -1, payload))  # reported if it is ever replayed
            return
        if isinstance(message, EpisodeStart):
            # Covered once the evidence includes the episode's first transition.
            kept.append(_Kept(message.session, message.global_step, payload, start=True))
        else:
            kept.append(_Kept(*position_of(message), payload))

    def on_tick(self) -> None:
        if self.isolated and self.bus.connected_routers() > 0:
            self._rejoin()
        if self._recheck_at is not None and time.monotonic() >= self._recheck_at and \
                not self.isolated and self.bus.connected_routers() > 0:
            self._recheck_at = None
            alive = self._alive_members() | self._alive_members()  # one may miss some
            for member in sorted(self.members - alive - {self.member}):
                log.info("monitor %s: member %s not back after the heal: gone", self.member,
                         member)
                self._on_member(member, gone=True)
        if not self.awaiting or self.isolated or self.bus.connected_routers() == 0:
            # Cut off, the handover may be on its way behind the dead link: taking the run
            # from the evidence at hand would score (into our caches, recovered after the heal)
            # steps the other side scores too. The wait goes on until we are back.
            return
        now = time.monotonic()
        for run_id, (member, deadline) in list(self.awaiting.items()):
            if deadline < now:
                log.warning("monitor %s: no handover of run %s from %s within %.1f s: taking it "
                            "from the evidence at hand", self.member, run_id, member,
                            HANDOVER_WAIT_S)
                self._take_over(run_id, self.checkpoints.get(run_id))

    # -- evidence -----------------------------------------------------------------------------
    def _state(self, run_id: str, handover_to: str | None = None) -> RunState:
        """The run's evidence held here (none: a state of no step), signed by this member."""
        fields = {"pool": self.name, "member": self.member, "handover_to": handover_to}
        snapshot = self.node.run_snapshot(run_id)
        if snapshot is None:
            return RunState(run_id=run_id, partition_id=self.partition_id, rule=self.rule,
                            global_step=None, **fields)
        return snapshot.model_copy(update=fields)

    def after_scored(self, run_id: str) -> None:
        """Publish the run's evidence every `state_every` scored messages."""
        n = self.since_state.get(run_id, 0) + 1
        if n < self.state_every:
            self.since_state[run_id] = n
            return
        self.publish_state(run_id)

    def publish_state(self, run_id: str) -> None:
        """Publish the run's evidence now (every few steps, or a refusal a successor keeps)."""
        self.since_state[run_id] = 0
        payload = encode(self._state(run_id))
        with self._lock:
            self._published[run_id] = payload
            if len(self._published) > self.max_runs:
                self._published.pop(next(iter(self._published)))
        self.bus.publish_raw(Keys(run_id).run_state, payload)
        if len(self.since_state) > self.max_runs:
            self.since_state.pop(next(iter(self.since_state)))

    def _hand_over(self, run_id: str, to: str) -> None:
        """Give the run to `to` with its evidence after the last step we scored; score it no
        more (once per run and membership)."""
        if (run_id, to) in self.offered:
            return
        if len(self.offered) > self.max_runs:
            self.offered.clear()  # bounded; a second offer of a run is harmless
        self.offered.add((run_id, to))
        state = self._state(run_id, handover_to=to)
        self.bus.publish(Keys(run_id).run_state, state)
        # Our own handover is the newest evidence of the run until its new owner publishes
        # some: should that one go first, we take the run back from here, not from an older
        # state of another member (a gap in the evidence: a restarted window).
        self._checkpoint(state)
        self.handovers_sent += 1
        self.node.drop_run(run_id)
        self.awaiting.pop(run_id, None)
        with self._lock:
            self._published.pop(run_id, None)

    def _on_state(self, state: RunState) -> None:
        if (state.member == self.member or state.pool != self.name
                or state.partition_id != self.partition_id):
            return
        if state.rule != self.rule:
            msg = (f"member {state.member} of pool {self.name} runs {state.rule}, this member "
                   f"{self.rule}: its evidence cannot be resumed")
            raise ProtocolError(msg)
        if state.handover_to is not None and state.timestamp < self.node.started_at:
            # A handover from an earlier life of this member id, offered again from the
            # sender's cache: not ours to resume from.
            self.stale_handovers += 1
            return
        run_id = state.run_id
        kept_state = self.checkpoints.get(run_id)
        if state.handover_to != self.member and kept_state is not None and not fresher(
                state, kept_state) and not (state.refused and not kept_state.refused):
            return  # older than the evidence kept (a cache offering it late): not resumed
        if not self._checkpoint(state):
            return
        if state.handover_to == self.member and run_id in self.awaiting:
            self._take_over(run_id, state)
            return
        # Deliveries the owner's evidence includes are not needed to take the run over.
        kept = self.backlog.get(run_id)
        positions = state_positions(state)
        if kept is not None and positions:
            while kept and kept[0].covered_by(positions):
                kept.popleft()

    def _checkpoint(self, state: RunState) -> bool:
        """Keep `state` as the run's newest evidence; False if there is no room for it."""
        self.checkpoints.pop(state.run_id)
        try:
            self.checkpoints.admit(state.run_id, lambda: state)
        except CapacityError:
            self.refused_runs += 1
            return False
        return True

    def _on_score(self, payload: bytes) -> None:
        """A verdict published (by anyone): the record of what was judged."""
        message = decode(payload)
        if isinstance(message, Score | ScoreBlock) and (
                message.partition_id != self.partition_id or message.rule != self.rule):
            return  # another detector's verdicts (a single monitor beside the pool)
        if isinstance(message, Score):
            self.node.mark_scored(message.run_id, (message.session, message.global_step))
        elif isinstance(message, ScoreBlock):
            last = int(message.columns()["global_step"].max())
            self.node.mark_scored(message.run_id, (message.session, last))
        else:
            msg = f"a {message.kind} message on a score key"
            raise ProtocolError(msg)

    def _newer(self, run_id: str, state: RunState) -> bool:
        """Whether `state` includes a step of some session that this member's evidence does
        not (by each session's own sequence, no clock)."""
        if not self.node.holds(run_id):
            return state.global_step is not None or state.refused is not None
        own = self.node.session_positions(run_id)
        return any(step > own.get(session, -1)
                   for session, step in state_positions(state).items())

    def _take_over(self, run_id: str, state: RunState | None) -> None:
        """Own the run from the first step nobody scored: restore the newest evidence, replay
        the backlog after it (silently up to the last step seen scored)."""
        self.awaiting.pop(run_id, None)
        self.takeovers += 1
        # What we published of the run before (a handover to a member since gone, older
        # evidence) is obsolete now: its cache must not offer it after a partition heals,
        # where a handover that never arrived would hand the run over from a step long past.
        self.bus.release(Keys(run_id).run_state)
        if state is not None and self._newer(run_id, state):
            try:
                self.node.restore_run(run_id, state)
            except RlguardError as exc:  # no room for it here, or evidence of another rule
                self.node.report_error("stream", Keys(run_id).perceived_stream, exc)
        base = self.node.position(run_id)  # for the log
        kept = self.backlog.pop(run_id) or deque()
        for entry in kept:
            payload = entry.payload
            try:
                self._replay(run_id, payload)
            except RlguardError as exc:  # bad input on the way: counted, the rest goes on
                self.node.report_error("stream", Keys(run_id).perceived_stream, exc, payload)
        log.info("monitor %s: took run %s over after step %s (%d kept deliveries)",
                 self.member, run_id, None if base is None else base[1], len(kept))

    def _replay(self, run_id: str, payload: bytes) -> None:
        message = self.node.decode_for(run_id, payload)
        held = self.node.session_positions(run_id)
        if isinstance(message, EpisodeStart):
            if message.global_step > held.get(message.session, -1):
                self.node.apply(run_id, message, payload)  # stale if its first step is scored
            return
        if self.node.covers(run_id, message):
            return  # in the evidence restored (its session's stream scored it)
        # Scored by someone (the scores are the record): replayed into the evidence only.
        judged = self.node.was_scored(run_id, position_of(message))
        if judged:
            self.replayed_silently += 1
        self.node.apply(run_id, message, payload, publish=not judged)

    def _answer(self, query: zenoh.Query) -> None:
        """Queries on `rlguard/<run>/monitor/state`: the evidence of the runs owned here."""
        wanted = zenoh.KeyExpr(str(query.key_expr))
        with self._lock:
            published = list(self._published.items())
        for run_id, payload in published:
            key = Keys(run_id).run_state
            if wanted.intersects(zenoh.KeyExpr(key)):
                query.reply(key, payload)
