"""Simulate one episode under the SCPS supervisor and return everything to log.

Per policy step: the scene from the live simulator and the agent's output go through
:class:`scps.Supervisor` (the object a user's own loop decides with), whose :class:`scps.Decision`
becomes the step's log fields. Speed, TTC and costs describe the state in which
the decision is taken; reward and ``crashed`` are the outcome of the executed action.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np

from record.logs.logfile import EpisodeRecord
from record.logs.metadata import policy_period_s
from record.logs.schema import ACTION_FIELDS, SCALAR_FIELDS
from record.runner.config import RunConfig, Task, episode_seed
from record.runner.supervised import SupervisedPolicy, agent_outputs, policy_dt_s, row_decisions
from record.sim.scenes import (
    batch_scene_columns,
    check_scene_env,
    ego_lanes,
    live_scene_columns,
    scenes_from_columns,
)
from scps.costs import custom_term_names
from scps.errors import ScpsError
from scps.history import stack_states
from scps.profiles import Profile, load_profile
from scps.supervisor import Decision, Supervisor


def check_custom_names(profile: Profile) -> None:
    """Refuse custom term names that are already log columns (they are logged by name).

    Raises:
        ScpsError: naming the term and the clashing column.
    """
    taken = {*SCALAR_FIELDS, *ACTION_FIELDS, "observation"}
    for term in (*profile.custom_constraints, *profile.custom_norms):
        if term.name in taken or term.name.startswith("scene_"):
            raise ScpsError(f"{term.source}: custom term {term.name!r}: the name is a log "
                            "column already (see docs/log-format.md); rename the term")


def supervisor_for(config: RunConfig) -> Supervisor:
    """The :class:`scps.Supervisor` of one recording configuration."""
    profile = load_profile(config.profile)
    check_custom_names(profile)
    return Supervisor(profile, method=config.method, delta=config.delta,
                      beta=config.beta, filter=config.filter, temperature=config.temperature)


def decision_fields(decision: Decision) -> dict[str, Any]:
    """A single decision's per-step log fields (every field except the environment's outcome).

    ``q_values`` is left out when the agent gave probabilities: it is then logged empty.
    """
    fields: dict[str, Any] = {
        "probs_base": decision.base, "probs_filtered": decision.filtered,
        "probs_shaped": decision.probs, "beta": float(decision.beta), "kl": float(decision.kl),
        "branch": int(decision.branch), "action": int(decision.action),
        "violation": decision.violation, "cost": decision.cost,
        "ttc_front": float(decision.ttc_front_s),
    }
    if decision.q_values.size:
        fields["q_values"] = decision.q_values
    for name, values in {**decision.constraints, **decision.norms}.items():
        fields[name] = values
    if decision.state is not None:  # the stateful terms' state the decision was taken in
        fields["state"] = {name: values[0] for name, values in decision.state.columns().items()}
    return fields


def _stack(steps: list[dict[str, Any]], n_actions: int,
           custom: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """Per-step fields -> the episode's columns; ``custom`` names the custom terms' columns."""
    columns: dict[str, np.ndarray] = {}
    for name, dtype in SCALAR_FIELDS.items():
        columns[name] = np.array([s[name] for s in steps], dtype=np.dtype(dtype))
    for name in ACTION_FIELDS:
        # a constraint that the profile does not enable is logged empty: (T, 0)
        width = n_actions if name in steps[0] else 0
        columns[name] = np.array([s.get(name, ()) for s in steps],
                                 dtype=np.float64).reshape(len(steps), width)
    for name in custom:
        columns[name] = np.array([s[name] for s in steps], dtype=np.float64
                                 ).reshape(len(steps), n_actions)
    for name in steps[0].get("state", {}):  # stateful terms' state: <term>.<name>, (T, ...)
        columns[name] = np.array([s["state"][name] for s in steps], dtype=np.float64)
    columns["observation"] = np.stack([s["observation"] for s in steps]).astype(np.float32)
    for name in steps[0]["scene"]:
        columns[name] = np.concatenate([s["scene"][name] for s in steps])
    return columns


def add_outcome(fields: dict[str, Any], *, episode: int, seed: int, step: int, dt_s: float,
                reward: float, terminated: bool, truncated: bool, info: dict[str, Any]) -> bool:
    """Add the outcome of the executed action to a step's fields; return whether it ended."""
    done = bool(terminated or truncated)
    fields.update(episode=episode, step=step, is_first=step == 0, is_last=done,
                  is_terminal=bool(terminated), truncated=bool(truncated and not terminated),
                  sim_time_s=step * dt_s, reward=float(reward), crashed=bool(info["crashed"]),
                  seed=seed)
    return done


def episode_record(steps: list[dict[str, Any]], n_actions: int,
                   custom: tuple[str, ...] = ()) -> EpisodeRecord:
    """One finished episode's log record from its steps' fields (``custom``: the profile's
    custom term names, :func:`scps.costs.custom_term_names`)."""
    columns = _stack(steps, n_actions, custom)
    executed = columns["action"].astype(np.int64)
    rows = np.arange(len(executed))
    summary = {
        "episode": int(steps[0]["episode"]), "seed": int(steps[0]["seed"]), "length": len(steps),
        "crashed": bool(columns["crashed"][-1]), "truncated": bool(columns["truncated"][-1]),
        "return": float(columns["reward"].sum()),
        "cost": float(columns["cost"][rows, executed].sum()),
        "violations": int((columns["violation"][rows, executed] > 0).sum()),
        "mean_speed": float(columns["speed"].mean()),
    }
    return EpisodeRecord(columns, summary)


class EpisodeSteps:
    """The log fields of one episode, step by step: the decision, then the environment's outcome.

    Both simulators (highway-env and :mod:`record.sim.batchsim`) and a user's own loop
    (:class:`record.runner.wrappers.LogRecorder`, through :meth:`of_policy`) feed an episode
    through this one object, so their logs are built by the same code.

    Args:
        agent: a :class:`record.agents.policy.QPolicy` or any agent
            :class:`record.runner.supervised.SupervisedPolicy` accepts.
        supervisor: the task configuration's supervisor.
        task: the task (configuration and experiment).
        episode: the episode index within the experiment.
        dt_s: the policy period [s].

    Attributes:
        state: the episode's :class:`scps.history.EpisodeState` for the profile's stateful
            terms (None without any): the next decision is taken in it; :meth:`outcome`
            advances it to the decided action's ``next_state``. A batched decision of several
            rows stacks the rows' states (``scps.history.stack_states``) and gives row i
            ``decision[i]``'s.
    """

    def __init__(self, agent: Any, supervisor: Supervisor, task: Task, episode: int,
                 dt_s: float) -> None:
        config = task.config
        rng = np.random.default_rng([config.base_seed, task.experiment, episode]) \
            if config.sample else None
        self._start(SupervisedPolicy(agent, supervisor), episode,
                    episode_seed(config.base_seed, task.experiment, episode), dt_s, rng)

    @classmethod
    def of_policy(cls, policy: SupervisedPolicy, *, episode: int, seed: int,
                  dt_s: float) -> EpisodeSteps:
        """The episode of a caller's own loop: its reset seed as given, the decisions the
        caller's ``policy`` takes (:meth:`observe`), drawn with the policy's generator."""
        steps = cls.__new__(cls)
        steps._start(policy, episode, seed, dt_s, policy.rng)
        return steps

    def _start(self, policy: SupervisedPolicy, episode: int, seed: int, dt_s: float,
               rng: np.random.Generator | None) -> None:
        self.policy, self.supervisor = policy, policy.supervisor
        self.episode, self.seed, self.dt_s, self.rng = episode, seed, dt_s, rng
        self.steps: list[dict[str, Any]] = []
        self._pending: dict[str, Any] = {}
        # the episode's state for the profile's stateful terms (None without any)
        self.state = self.supervisor.initial_state(dt_s=dt_s) \
            if self.supervisor.stateful_names else None
        self._next_state = self.state

    def decide(self, obs: np.ndarray, scene: dict[str, np.ndarray], speed: float) -> int:
        """The supervised decision in the current state; returns the action to execute."""
        decision = self.policy.decide(obs, scenes_from_columns(scene), rng=self.rng,
                                      state=self.state)
        return self.take(decision, obs, scene, speed)

    def take(self, decision: Decision, obs: np.ndarray, scene: dict[str, np.ndarray],
             speed: float) -> int:
        """Log ``decision``, taken in the current state (in :attr:`state`, observation ``obs``,
        ragged ``scene`` columns, ego ``speed``); returns the action to execute."""
        self._next_state = decision.next_state
        fields = decision_fields(decision)
        fields.update(observation=np.asarray(obs, dtype=np.float32), scene=scene,
                      speed=float(speed), ego_lane=int(ego_lanes(scene)[0]))
        self._pending = fields
        return int(fields["action"])

    @property
    def pending_action(self) -> int | None:
        """The action of the decision awaiting its outcome, None when there is none."""
        return int(self._pending["action"]) if self._pending else None

    def outcome(self, reward: float, terminated: bool, truncated: bool, crashed: bool) -> bool:
        """Record the executed action's outcome; returns whether the episode is over."""
        fields = self._pending
        done = add_outcome(fields, episode=self.episode, seed=self.seed, step=len(self.steps),
                           dt_s=self.dt_s, reward=reward, terminated=terminated,
                           truncated=truncated, info={"crashed": crashed})
        self.steps.append(fields)
        self.state = self._next_state  # the decision's action was executed
        self._pending = {}
        return done

    def record(self) -> EpisodeRecord:
        """The finished episode's log record."""
        return episode_record(self.steps, self.policy.agent.n_actions,
                              custom_term_names(self.supervisor.profile))


def simulate_episode(env: Any, agent: Any, supervisor: Supervisor, task: Task,
                     episode: int) -> EpisodeRecord:
    """Run one episode of ``task`` to its end and return its log record.

    Args:
        env: a highway-env environment built from the task's env config.
        agent: a :class:`record.agents.policy.QPolicy` or :class:`record.agents.policy.FunctionAgent`.
        supervisor: the task configuration's supervisor.
        task: the task (configuration and experiment).
        episode: the episode index within the experiment.
    """
    steps = EpisodeSteps(agent, supervisor, task, episode, policy_dt_s(env))
    obs, _ = env.reset(seed=steps.seed)
    check_scene_env(env)
    done = False
    while not done:
        action = steps.decide(obs, live_scene_columns(env), env.unwrapped.vehicle.speed)
        obs, reward, terminated, truncated, info = env.step(action)
        done = steps.outcome(reward, terminated, truncated, info["crashed"])
    return steps.record()


def decide_row(steps: EpisodeSteps, decision: Decision, obs: np.ndarray,
               scene: dict[str, np.ndarray], speed: float) -> int:
    """One row's step of a batched frame: its decision (:func:`decide_group`) logged by the
    row's :class:`EpisodeSteps` (which takes the decision's ``next_state`` as the episode's
    state once the action is executed); returns the action to execute."""
    return steps.take(decision, obs, scene, speed)


def decide_group(group: Sequence[EpisodeSteps], obs: np.ndarray,
                 scenes: Sequence[dict[str, np.ndarray]]) -> list[Decision]:
    """The decisions of rows with one agent and one supervisor, in one agent call and one
    :meth:`scps.Supervisor.decide_batch` call, each as its episode's :meth:`EpisodeSteps.decide`
    takes it alone: its own generator under ``--sample``, its own state with stateful terms.

    Args:
        group: the rows' episodes.
        obs: (n, ...) their observations.
        scenes: their ragged scene columns.
    """
    first = group[0]
    scene = scenes_from_columns(_concatenate(scenes))
    states = [steps.state for steps in group if steps.state is not None]
    state = stack_states(states) if states else None
    outputs = agent_outputs(first.policy.agent, obs)
    batch = first.policy.decide_outputs(scene, outputs, state=state)
    return row_decisions(batch, [steps.rng for steps in group], first.supervisor, scene, state)


def decide_frame(rows: Sequence[tuple[int, EpisodeSteps]], obs: np.ndarray,
                 scenes: Sequence[dict[str, np.ndarray]], speeds: np.ndarray) -> dict[int, int]:
    """The actions of a frame's active rows, decided per (agent, supervisor) among them in one
    batch (:func:`decide_group`).

    Bit-identical to :meth:`EpisodeSteps.decide` row by row (:func:`decide_frame_rowwise`, the
    slow reference): every state's decision depends on that state (and its episode's state)
    alone.

    Args:
        rows: (simulator row, its episode) of every active row.
        obs: (B, ...) the frame's observations, indexed by simulator row.
        scenes: per active row (in ``rows``' order), its ragged scene columns.
        speeds: (B,) the egos' speeds, indexed by simulator row.

    Returns:
        simulator row -> action to execute.
    """
    groups: dict[tuple[int, int], list[int]] = {}
    for position, (_, steps) in enumerate(rows):
        key = (id(steps.policy.agent), id(steps.supervisor))
        groups.setdefault(key, []).append(position)
    actions: dict[int, int] = {}
    for positions in groups.values():
        decisions = decide_group([rows[p][1] for p in positions], obs[[rows[p][0] for p in positions]],
                                 [scenes[p] for p in positions])
        for position, decision in zip(positions, decisions, strict=True):
            row, steps = rows[position]
            actions[row] = decide_row(steps, decision, obs[row], scenes[position],
                                      float(speeds[row]))
    return actions


def decide_frame_rowwise(rows: Sequence[tuple[int, EpisodeSteps]], obs: np.ndarray,
                         scenes: Sequence[dict[str, np.ndarray]],
                         speeds: np.ndarray) -> dict[int, int]:
    """:func:`decide_frame` one state at a time (:meth:`EpisodeSteps.decide`): the slow
    reference the batched frame is tested against."""
    return {row: steps.decide(obs[row], scene, float(speeds[row]))
            for (row, steps), scene in zip(rows, scenes, strict=True)}


def _concatenate(columns: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Ragged scene columns of several states, one after the other."""
    return {name: np.concatenate([c[name] for c in columns]) for name in columns[0]}


def simulate_batch(sim: Any, jobs: Sequence[tuple[Task, int]], policy_for: Callable[[Task], Any],
                   supervisor_for_task: Callable[[Task], Supervisor], *,
                   batched: bool = True) -> Iterator[EpisodeRecord]:
    """Run episodes B at a time in a :class:`record.sim.batchsim.BatchHighway`; records in job order.

    :func:`simulate_batch_finished` with its records put back in the order of ``jobs``.
    """
    finished: dict[int, EpisodeRecord] = {}
    next_out = 0
    for index, record in simulate_batch_finished(sim, jobs, policy_for, supervisor_for_task,
                                                 batched=batched):
        finished[index] = record
        while next_out in finished:
            yield finished.pop(next_out)
            next_out += 1


def simulate_batch_finished(sim: Any, jobs: Sequence[tuple[Task, int]],
                            policy_for: Callable[[Task], Any],
                            supervisor_for_task: Callable[[Task], Supervisor], *,
                            batched: bool = True) -> Iterator[tuple[int, EpisodeRecord]]:
    """Run episodes B at a time in a :class:`record.sim.batchsim.BatchHighway`, each record as
    soon as its episode ends.

    Every row runs one episode at a time exactly as :func:`simulate_episode` would (the same
    seed, decisions and fields); a row whose episode ends is reset with the next job's seed.

    Args:
        sim: the batch simulator, built from the jobs' (common) environment config.
        jobs: (task, episode) pairs, all of that environment.
        policy_for: the policy of a task.
        supervisor_for_task: the supervisor of a task.
        batched: decide each frame's rows together (:func:`decide_frame`); False decides them
            one at a time (:func:`decide_frame_rowwise`, the reference: the same records).

    Yields:
        ``(position in jobs, record)`` per job, in the order the episodes end.
    """
    dt_s = policy_period_s(sim.config)
    queue = iter(enumerate(jobs))
    rows: list[tuple[int, EpisodeSteps] | None] = [None] * sim.batch
    decide = decide_frame if batched else decide_frame_rowwise

    def start(row: int) -> int | None:
        """Give ``row`` the next job; its reset seed, or None when no job is left."""
        item = next(queue, None)
        if item is None:
            rows[row] = None
            return None
        index, (task, episode) = item
        rows[row] = (index, EpisodeSteps(policy_for(task), supervisor_for_task(task), task,
                                         episode, dt_s))
        return rows[row][1].seed  # type: ignore[index]

    def restart(candidates: list[int]) -> np.ndarray | None:
        seeds = {row: start(row) for row in candidates}
        resets = {row: seed for row, seed in seeds.items() if seed is not None}
        return sim.reset(list(resets.values()), list(resets)) if resets else None

    obs = restart(list(range(sim.batch)))
    while obs is not None and any(item is not None for item in rows):
        active = [(row, item[1]) for row, item in enumerate(rows) if item is not None]
        scenes = [batch_scene_columns(sim, row) for row, _ in active]
        actions = np.zeros(sim.batch, dtype=np.int64)
        for row, action in decide(active, obs, scenes, sim.speed[:, 0]).items():
            actions[row] = action
        obs, reward, terminated, truncated, info = sim.step(actions)
        ended = []
        for row, item in enumerate(rows):
            if item is not None and item[1].outcome(reward[row], terminated[row], truncated[row],
                                                    info["crashed"][row]):
                yield item[0], item[1].record()
                ended.append(row)
        if ended:
            reset_obs = restart(ended)
            obs = obs if reset_obs is None else reset_obs
