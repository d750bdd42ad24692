"""A rover's own decision maker in decentralized mode (SPEC §6): the policy on board, fed this
rover's knowledge — its own vision and the other rovers' shares — and nothing of the world's.

Same information, same actions. The coordinator's policy sees every decision's observation, in
order, and a stateful policy (belief memory, visit counts, a seeded RNG) depends on that whole
stream. So every rover feeds its own instance of the policy every decision's observation, in
order, built by the same `ObsAssembler` from the same states: decision d's observation is
complete once every rover whose state the last decision changed (the vision's `updated`) has
shared it. The other rovers' decisions go through the policy's `observe` where it has one (its
memory without the forward pass: policies.base), else its `act`. A policy that plans jointly once a
round (rainbow-fleet's shield from 4 rovers: `starts_round`, `round_plan`, `take_plan`) plans at the
turn that starts the round only on the rover whose turn it is, which sends the plan to the fleet
(`send_plan`); the others take it for that decision instead of making it again, so that the fleet
plans each round once, not once per rover. The
rover uses the action only at its own turn, after the same `blender_guard` on the same positions
and carrying the coordinator would have had. With no faults the fleet plays the centralized
episodes action for action (tests/test_decentralized.py).

At its turn (its own vision of decision d says so: in decentralized mode the world always sends
the rover whose turn it is its vision) a rover waits up to --share-wait for the shares of every
decision up to d. Past it, it feeds the policy what it has for the decisions still incomplete and
decides: a stale decision, counted (`stale_decisions`) with its age (`stale_age:<k>`): d minus the
newest decision up to which its information was complete. While a rover whose share it lacks has
no liveliness (it crashed), it waits on instead (`held_for_down`), as the centralized coordinator
pauses: restarted, that rover is sent the pending decision's vision again and shares it. A share that comes after its decision
was fed still updates that rover's state for the decisions to come (`late_shares`); a copy of one
already taken (re-shared on a re-sent vision) is a duplicate.
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

from policies.base import Policy, PolicyError, checked_act, checked_observe, checked_reset
from radio import timeline
from radio.wire import DONE_RUNNING, NO_DECISION, Counters
from worldsim.config import WorldConfig
from worldsim.knowledge import KnownMap, ObsAssembler, blender_guard, history_states

log = logging.getLogger("lunarfleet.rover")
START_GRACE_S = 0.25  # states of an episode whose start has not come for this long: ask the world for it
# (decision, action, policy_us, onboard_us, guarded, report_ns, report_us): what the agent puts as the act
SendAct = Callable[[int, int, int, int, bool, int, int], None]
SendPlan = Callable[[int, dict[str, Any]], None]  # (decision, `plan` body): what the agent puts as the round plan


@dataclass
class Pending:
    """What a rover has of one decision not fed to its policy yet: the rovers whose state the last
    decision changed (`updated`: their states are needed), and the states in so far (rover ->
    (send ns, receive ns, body))."""

    need: set[int] = field(default_factory=set)
    states: dict[int, tuple[int, int, dict[str, Any]]] = field(default_factory=dict)


class Onboard:
    """Rover `rover`'s policy and knowledge; every entry point takes the one lock, so that the
    visions (the agent's loop), the shares and the episode starts (Zenoh's threads) and the
    share-wait deadline (a thread of its own) meet one state. Whichever thread completes a
    decision feeds it: no hand-off to another thread on the decision path."""

    def __init__(self, rover: int, cfg: WorldConfig, policy: Policy, counters: Counters, send_act: SendAct,
                 fail: Callable[[str], None], share_wait_s: float, blender_sync: bool,
                 policy_timeout_s: float | None = None, send_plan: SendPlan | None = None):
        self.i, self.cfg, self.n, self.policy, self.counters = rover, cfg, cfg.n_rovers, policy, counters
        self.fail = fail  # a failing policy: the rover's one line, and the run stops
        self.send_act, self.share_wait_s, self.blender_sync = send_act, share_wait_s, blender_sync
        self.policy_timeout_s, self.send_plan = policy_timeout_s, send_plan
        self.joint = callable(getattr(policy, "starts_round", None)) and send_plan is not None  # plans once a round
        self.plans: dict[int, dict[str, Any]] = {}  # the round plans other rovers sent, by decision, not fed yet
        self._cond = threading.Condition(threading.RLock())
        self.episode, self.did0 = -1, 0
        self.down: set[int] = set()  # rovers whose liveliness is gone
        self.early: list[tuple[int, int, int, int, dict[str, Any]]] = []  # states of an episode not started here yet
        # the share-wait thread, idle, looks this often (sooner than any new deadline), and when it will look next
        self._poll_s, self._wake_at = min(share_wait_s / 2, 0.25), float("inf")
        self._fresh()
        threading.Thread(target=self._deadlines, name="share-wait", daemon=True).start()

    def _fresh(self) -> None:
        """An episode's empty knowledge."""
        self.obs = ObsAssembler(self.cfg)
        self.known = KnownMap(self.cfg)
        self._unfolded: list[tuple[bytes, Any]] = []  # (vision, pos) taken since `belief` last folded them
        self._shown = NO_DECISION  # the newest decision a `belief` went out with
        self.positions, self.carrying, self.blender = [[0, 0] for _ in range(self.n)], [False] * self.n, [0, 0]
        self.latest = [NO_DECISION] * self.n  # the decision of the newest state taken, per rover
        self.fed = NO_DECISION  # the newest decision fed to the policy
        self.pending: dict[int, Pending] = {}
        self.turn: int | None = None  # the decision of this rover's turn, not decided yet
        self.deadline = 0.0
        self.awaiting_plan: int | None = None  # the decision whose round plan it waits for

    def belief(self) -> dict[str, Any] | None:
        """The `belief` body of what this rover knows of the map, if it learned of a decision since the last."""
        with self._cond:
            if self.fed == self._shown or self.episode < 0:
                return None
            self._shown = self.fed
            for vision, pos in self._unfolded:
                self.known.fold(vision, pos)
            self._unfolded.clear()
            return {"rover": self.i, "episode": self.episode, "fed": self.fed, "grid": self.known.cells()}

    def needs_start(self) -> bool:
        """Whether it has held states of an episode it was never told the start of for START_GRACE_S (restarted
        while the world was down, say: the world's re-sent visions reach it, its `start` and history did not;
        at an episode's start a share may come a moment before the start itself)."""
        with self._cond:
            return bool(self.early) and time.time_ns() - self.early[0][3] > START_GRACE_S * 1e9

    def presence(self, rover: int, alive: bool) -> None:
        """Rover `rover`'s liveliness came or went (the agent's presence callback)."""
        with self._cond:
            (self.down.discard if alive else self.down.add)(rover)

    def _missing(self) -> set[int]:
        """The rovers whose states this rover still lacks for the decisions up to its turn."""
        out = {r for r, d in enumerate(self.latest) if d == NO_DECISION}
        for d in range(self.fed + 1, (self.turn if self.turn is not None else self.fed) + 1):
            p = self.pending.get(d)
            out |= p.need - p.states.keys() if p is not None else set()
        if self.awaiting_plan is not None and self.awaiting_plan > self.fed:
            out.add((self.awaiting_plan - self.did0) % self.n)  # the planner
        return out

    def start(self, episode: int, seed: int, did0: int) -> None:
        """The world's `start`: reset the policy, forget the last episode, take what came early."""
        with self._cond:
            if episode <= self.episode:
                self.counters.duplicates["start"] += 1
                return
            try:
                checked_reset(self.policy, self.cfg, None, seed)
            except PolicyError as e:
                self.fail(f"policy {self.policy.name} failed on board rover {self.i} at episode {episode}, reset: {e}")
                return
            self.episode, self.did0 = episode, did0
            self._fresh()
            self.fed = did0 - 1
            early, self.early = [s for s in self.early if s[4]["episode"] == episode], []
            for rover, did, ts, t_recv, body in early:
                self._take(rover, did, ts, t_recv, body)
            self.guarded_advance(False)

    def on_state(self, rover: int, did: int, ts: int, body: dict[str, Any]) -> str:
        """A state of decision `did`: this rover's own vision or rover `rover`'s share (checked by
        the agent). Returns what happened to it."""
        t_recv = time.time_ns()
        with self._cond:
            if body["episode"] > self.episode:
                self.early.append((rover, did, ts, t_recv, body))
                return "early"
            if body["episode"] < self.episode:
                self.counters.drop("share" if rover != self.i else "vision", "wrong_episode",
                                   f"state of episode {body['episode']}, running {self.episode}")
                return "wrong_episode"
            outcome = self._take(rover, did, ts, t_recv, body)
            self.guarded_advance(False)
            return outcome

    def on_plan(self, rover: int, did: int, body: dict[str, Any]) -> str:
        """Rover `rover`'s round plan of decision `did` (checked by the agent). Returns what happened to it."""
        with self._cond:
            if body["episode"] < self.episode:
                self.counters.drop("plan", "wrong_episode", f"plan of episode {body['episode']}, running {self.episode}")
                return "wrong_episode"
            if did <= self.fed:  # its decision was fed without it: planned here
                self.counters.recv["late_plans"] += 1
                return "late"
            if did in self.plans:
                self.counters.duplicates["plan"] += 1
                return "duplicate"
            self.plans[did] = body
            self.guarded_advance(False)
            return "taken"

    def _plan_taken(self, d: int, obs: Any) -> bool:
        """Whether another rover's decision `d` can be fed: it starts no round plan here, or the plan its
        rover made is in (and given to the policy). Without it the policy would make the plan itself."""
        if not self.joint or not self.policy.starts_round(obs):
            return True
        plan = self.plans.pop(d, None)
        if plan is None:
            self.awaiting_plan = d
            return False
        try:
            self.policy.take_plan(plan)
        except ValueError as e:
            self.counters.drop("plan", "bad_plan", str(e))
            return False
        return True

    def history(self, body: dict[str, Any]) -> str:
        """The world's history of the running episode, sent to this rover restarted mid-episode (after the
        episode's start, before its vision of the pending decision): every decision before the pending one
        fed to the policy as it first was — its memory rebuilt — and the states of the pending decision the
        other rovers shared while it was down taken as their shares. Returns what happened to it."""
        with self._cond:
            if body["episode"] != self.episode or self.fed != self.did0 - 1 or body["did0"] != self.did0:
                self.counters.duplicates["history"] += 1  # it knows the episode already
                return "duplicate"
            states, pending = history_states(body, self.cfg), body["pending"]
            try:
                for d in range(self.did0, pending):
                    for rover, state in states.get(d, []):
                        self._apply(rover, d, state)
                    self.fed, obs = d, self.obs.build((d - self.did0) % self.n)
                    if (d - self.did0) % self.n == self.i:
                        checked_act(self.policy, obs, self.policy_timeout_s)
                    else:
                        checked_observe(self.policy, obs, self.policy_timeout_s)
            except PolicyError as e:
                self.fail(f"policy {self.policy.name} failed on board rover {self.i} at episode {self.episode}, "
                          f"replaying decision {self.fed - self.did0}: {e}")
                return "failed"
            self.plans = {d: p for d, p in self.plans.items() if d > self.fed}  # made here in the replay
            for d in sorted(d for d in self.pending if d < pending):  # shares that came before it: late now
                for rover, (_, _, state) in self.pending.pop(d).states.items():
                    self._apply(rover, d, state)
            # its own state of the pending decision comes with the vision the world re-sends it (which says whose
            # turn it is)
            shared = [r for r, _ in states.get(pending, [])]
            for rover, state in states.get(pending, []):
                if rover != self.i:
                    self._take(rover, pending, 0, time.time_ns(), {**state, "updated": shared, "done": DONE_RUNNING,
                                                                   "turn": (pending - self.did0) % self.n})
            self.counters.recv["replayed_decisions"] += pending - self.did0
            self.guarded_advance(False)
            return "replayed"

    def _take(self, rover: int, did: int, ts: int, t_recv: int, body: dict[str, Any]) -> str:
        p = self.pending.get(did)
        if did == self.latest[rover] or (p is not None and rover in p.states):  # re-shared on a re-sent vision
            self.counters.duplicates["share"] += rover != self.i  # (the agent counted its own vision's copy)
            return "duplicate"
        if did <= self.fed:
            self._apply(rover, did, body)  # too late for its decision, not for the ones to come
            self.counters.recv["late_shares"] += rover != self.i
            return "late"
        p = self.pending.setdefault(did, Pending())
        p.need.update(body["updated"])
        p.states[rover] = (ts, t_recv, body)
        if rover == self.i and body["turn"] == self.i and body["done"] == DONE_RUNNING and self.turn != did:
            self.turn, self.deadline = did, time.monotonic() + self.share_wait_s
            if self.deadline < self._wake_at:  # never, idle: it looks again sooner (no thread switch here)
                self._cond.notify_all()
        return "taken"

    def _apply(self, rover: int, did: int, body: dict[str, Any]) -> None:
        """Rover `rover`'s state as of decision `did` into the observation, unless a newer one is in."""
        if did <= self.latest[rover]:
            return
        self.latest[rover] = did
        self.obs.report(rover, body["vision"], body["pos"], body["mine"], body["blender"], body["carrying"])
        self._unfolded.append((body["vision"], body["pos"]))  # folded by `belief`, off the decision path
        self.positions[rover], self.carrying[rover], self.blender = body["pos"], body["carrying"], body["blender"]

    def _complete(self, p: Pending | None) -> bool:
        """Whether a decision's observation can be built as the coordinator's would be: every state
        the world sent for it is here, and every rover's state is known."""
        if p is None or not p.need <= p.states.keys():
            return False
        return all(d != NO_DECISION or r in p.states for r, d in enumerate(self.latest))

    def _advance(self, force: bool) -> None:
        """Feed the policy every decision whose information is complete, in order; with `force`
        (the share wait is over), every decision up to this rover's turn, on what it has."""
        first_forced: int | None = None
        t0 = time.perf_counter_ns()
        if (force and self.fed == self.did0 - 1 and all(d == NO_DECISION for d in self.latest)
                and self.pending and min(self.pending) > self.did0 + self.n):
            self.fed = min(self.pending) - 1  # joined mid-episode without the world's history: nothing earlier is fed
            self.counters.recv["joined_mid_episode"] += 1
        while True:
            d = self.fed + 1
            p = self.pending.get(d)
            turn = (d - self.did0) % self.n
            forcing = force and self.turn is not None and d <= self.turn
            if turn == self.i and self.turn != d and not forcing:
                return  # its own turn: decided once its own vision says the decision is pending
            if not self._complete(p):
                if not forcing:
                    return
                first_forced = d if first_forced is None else first_forced
            latest = (0, 0)
            if p is not None:
                if any(body["done"] != DONE_RUNNING for _, _, body in p.states.values()):
                    return  # the episode's final state: nothing to decide
                for rover, (ts, t_recv, body) in p.states.items():
                    self._apply(rover, d, body)  # (taken once: a second time for the same decision is a no-op)
                    latest = max(latest, (t_recv, ts))
            obs = self.obs.build(turn)
            if turn != self.i and not self._plan_taken(d, obs):
                if not forcing:
                    return
                first_forced = d if first_forced is None else first_forced
            self.pending.pop(d, None)
            self.fed = d
            if self.plans:
                self.plans = {k: v for k, v in self.plans.items() if k > d}
            if turn != self.i:  # another rover's turn, for the memory only: `observe` skips a network's forward pass
                checked_observe(self.policy, obs, self.policy_timeout_s)
                continue
            t_policy = time.perf_counter_ns()
            timeline.mark("policy_start", d, t_policy)
            action = checked_act(self.policy, obs, self.policy_timeout_s)
            timeline.mark("policy_end", d)
            if d == self.turn:
                policy_us = (time.perf_counter_ns() - t_policy) // 1000
                plan = self.policy.round_plan() if self.joint else None
                if plan is not None:  # this turn started a round: the others take its plan
                    self.send_plan(d, {"rover": self.i, "episode": self.episode, **plan})
                age = 0 if first_forced is None else d - first_forced + 1
                self._decide(d, action, policy_us, t0, age, latest)
                return

    def _decide(self, d: int, action: int, policy_us: int, t0: int, age: int, latest: tuple[int, int]) -> None:
        """This rover's turn: the guard, the stale count, the act."""
        guarded = False
        if self.blender_sync:
            action, guarded = blender_guard(action, self.i, self.positions, self.carrying, self.blender,
                                            self.cfg.zone_radius)
        if age:
            self.counters.recv["stale_decisions"] += 1
            self.counters.recv[f"stale_age:{age}"] += 1
        self.counters.recv["decided"] += 1
        self.counters.recv["guard_overrides"] += guarded
        self.turn = None
        t_recv, ts = latest
        self.send_act(d, action, policy_us, (time.perf_counter_ns() - t0) // 1000, guarded, ts,
                      max(0, t_recv - ts) // 1000)

    def _deadlines(self) -> None:
        """The share wait: at its end, decide on what is here. Idle, the thread looks every half
        wait, so that a turn's start need not wake it: a wake-up per turn cost the decision path a
        thread switch and a GIL hand-over just as the share it waits for came in."""
        with self._cond:
            while True:
                now = time.monotonic()
                if self.turn is None:
                    self._wake_at = now + self._poll_s
                    self._cond.wait(self._poll_s)
                    continue
                left = self.deadline - now
                if left > 0:
                    self._wake_at = self.deadline
                    self._cond.wait(left)
                    continue
                self._wake_at = float("inf")
                if self._missing() & self.down:  # it is coming back (or the coordinator stops the run)
                    self.counters.recv["held_for_down"] += 1
                    self.deadline = time.monotonic() + self.share_wait_s
                    continue
                self.guarded_advance(True)
                self.turn = None  # decided, or the episode ended under it

    def guarded_advance(self, force: bool) -> None:
        """`_advance`, with a failing policy reported once (`fail`) instead of raised into a
        Zenoh thread."""
        try:
            self._advance(force)
        except PolicyError as e:
            self.turn = None
            at = self.fed - self.did0
            self.fail(f"policy {self.policy.name} failed on board rover {self.i} at episode {self.episode}, "
                      f"decision {at}: {e}")
