"""`ClosedLoopWorld`: synthetic scenarios driven in closed loop, batched over rows (no TorchRL).

Each row drives one scenario (rows may share one: the G rollouts of a GRPO group). A step takes each
row's trajectory (8 poses at 0.5 s, rear-axle frame, as the policy writes it) and

1. tracks it with the PDM scorer's own simulation (`scoring.trajectory.resample_grouped` +
   `scoring.simulation.simulate`: LQR tracker and kinematic bicycle, from the ego's current full state,
   on the scorer's microsecond clock), executing the first ``replan_interval_s`` (default 0.5 s);
2. moves the agents over those frames: the log replayed (non-reactive), or reactive IDM drivers that see
   the ego (`sim.agents`); the lights run their schedule;
3. checks the executed states (`sim.step_checks.step_checks`: NC with nuPlan's at-fault logic, DAC, TTC),
   the plan's comfort (PDM comfort of its 4 s tracked simulation), progress along the route and speed;
4. ends rows (at-fault collision, leaving the drivable area, route completed, time limit, invalid action)
   and re-renders the camera from each row's new pose (`sim.render.Renderer`).

The episode scores (`scores`: CLS, route completion, HD-Score and their parts) are defined in
``docs/closed_loop.md``. At the first step a row's states are exactly what `scoring.PDMScorer` simulates
for the same trajectory of the logged scene (tested).

Example:
    >>> import torch
    >>> from explorevla_rl.sim.builder import build_scenario
    >>> from explorevla_rl.sim.world import ClosedLoopWorld
    >>> scenario = build_scenario(seed=5, road_type="straight", duration_s=2.0)
    >>> world = ClosedLoopWorld([scenario], image_hw=(8, 14))
    >>> v = float(world.observation()["velocity_mps"][0, 0])
    >>> action = torch.zeros(1, 8, 3)
    >>> action[0, :, 0] = v * 0.5 * torch.arange(1, 9)  # straight on at the current speed
    >>> out = world.step(action)
    >>> out["reward"].shape, bool(out["done"][0]), world.observation()["image"].shape
    (torch.Size([1]), False, torch.Size([1, 2, 3, 8, 14]))
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from enum import IntEnum

import torch
from torch import Tensor

from explorevla_rl import schema
from explorevla_rl.scoring import comfort as comfort_fn
from explorevla_rl.scoring import metrics as M
from explorevla_rl.scoring.polyline import polyline_project
from explorevla_rl.scoring.simulation import StateIndex, initial_state, simulate
from explorevla_rl.scoring.trajectory import resample_grouped
from explorevla_rl.sim import agents as agent_model
from explorevla_rl.sim import functional as F
from explorevla_rl.sim.batch import collate_scenarios
from explorevla_rl.sim.render import Renderer
from explorevla_rl.sim.scenario import DT_S, Scenario
from explorevla_rl.sim.step_checks import map_context, step_checks

__all__ = ["REWARD_WEIGHTS", "SCORE_KEYS", "STEP_TERMS", "ClosedLoopWorld", "EndReason"]

#: the per-step reward: NC x DAC x (5 progress x K + 5 TTC + 2 comfort) / 12 / K (K steps per episode)
REWARD_WEIGHTS = {"progress": 5.0, "ttc": 5.0, "comfort": 2.0}
STEP_TERMS = ("nc", "dac", "ttc", "comfort", "progress")
SCORE_KEYS = (
    "cls",
    "nc",
    "dac",
    "ddc",
    "making_progress",
    "ep",
    "ttc",
    "speed_limit",
    "comfort",
    "route_completion",
    "hd_score",
    "collision",
    "offroad",
    "invalid",
)
_COMMAND_LOOKAHEAD_M = 80.0  # the command looks this far along the route (as the scenes' command)
_COMMAND_TURN_RAD = math.pi / 6
_US_PER_FRAME = round(DT_S * 1e6)


class EndReason(IntEnum):
    """Why a row's episode ended (0 while it runs).

    Example:
        >>> EndReason(1).name
        'COLLISION'
    """

    RUNNING = 0
    COLLISION = 1
    OFFROAD = 2
    ROUTE_COMPLETED = 3
    TIME_LIMIT = 4
    INVALID_ACTION = 5


def _substeps(replan_interval_s: float) -> int:
    n = round(replan_interval_s / DT_S)
    if not 1 <= n <= 40 or abs(n * DT_S - replan_interval_s) > 1e-9:
        raise ValueError(
            f"replan_interval_s={replan_interval_s} must be a multiple of {DT_S} s between {DT_S} "
            "and 4.0 s (the tracked plan covers 4 s)"
        )
    return n


class ClosedLoopWorld:
    """Scenarios driven in closed loop, one episode per row, stepped together.

    Args:
        scenarios: the `Scenario` s (one duration).
        rows: the scenario of each row (default: one row per scenario); rows of one scenario start alike.
        reactive: reactive IDM agents (`sim.agents`) instead of the replayed log.
        replan_interval_s: time executed per step (a multiple of 0.1 s, at most 4 s).
        image_hw: camera size; ``None`` renders nothing (the observation's images stay black).
        device: where the state lives (the scenarios are collated there).

    Shapes (B rows): `step` takes ``action [B, 8, 3]``; `observation` gives ``image`` uint8
    ``[B, 2, 3, H, W]`` (0.5 s ago and now), ``velocity_mps`` / ``acceleration_mps2`` ``[B, 2]`` (body frame),
    ``command`` int64 ``[B]``; `scores` gives ``[B]`` per `SCORE_KEYS`.

    Example:
        >>> from explorevla_rl.sim.builder import build_scenario
        >>> world = ClosedLoopWorld([build_scenario(seed=1, road_type="curve", duration_s=1.0)], rows=[0, 0],
        ...                         image_hw=None)
        >>> world.num_rows, world.max_steps, world.reset() is None
        (2, 2, True)
    """

    def __init__(
        self,
        scenarios: Sequence[Scenario],
        *,
        rows: Sequence[int] | Tensor | None = None,
        reactive: bool = False,
        replan_interval_s: float = 0.5,
        image_hw: tuple[int, int] | None = (64, 112),
        device: torch.device | str | None = None,
    ) -> None:
        self.scenarios = list(scenarios)
        if not self.scenarios:
            raise ValueError("ClosedLoopWorld needs at least one scenario")
        durations = {sc.duration_s for sc in self.scenarios}
        if len(durations) != 1:
            raise ValueError(f"scenarios of one world share their duration, got {sorted(durations)}")
        self.duration_s = durations.pop()
        self.device = torch.device(device) if device is not None else torch.device("cpu")
        self.batch = collate_scenarios(self.scenarios, device=self.device)
        self.ctx = map_context(self.batch)
        S = len(self.scenarios)
        row_index = torch.as_tensor(list(range(S)) if rows is None else rows, dtype=torch.int64).reshape(-1)
        if row_index.numel() == 0 or int(row_index.min()) < 0 or int(row_index.max()) >= S:
            raise ValueError(f"rows must index the {S} scenarios (0..{S - 1}), got {row_index.tolist()[:10]}")
        self.row_scenario = row_index.to(self.device)
        self.reactive = bool(reactive)
        self.replan_interval_s = float(replan_interval_s)
        self.substeps = _substeps(self.replan_interval_s)
        self.max_steps = max(1, int(self.duration_s / self.replan_interval_s + 1e-9))
        self.num_frames = self.max_steps * self.substeps + 1
        self.image_hw = None if image_hw is None else (int(image_hw[0]), int(image_hw[1]))
        self.renderer = None
        if self.image_hw is not None:

            self.renderer = Renderer(self.scenarios, image_hw=self.image_hw, device=self.device)
        self._allocate()
        self.reset()

    # ----------------------------------------------------------------------------------------------
    @property
    def num_rows(self) -> int:
        return int(self.row_scenario.shape[0])

    def _allocate(self) -> None:
        B, Fr, K = self.num_rows, self.num_frames, self.max_steps
        A = self.batch.agent_pose.shape[1]
        f64, dev = torch.float64, self.device
        H, W = self.image_hw if self.image_hw is not None else (1, 1)
        self.frame = torch.zeros(B, dtype=torch.int64, device=dev)
        self.steps = torch.zeros(B, dtype=torch.int64, device=dev)
        self.ego = torch.zeros(B, Fr, len(StateIndex), dtype=f64, device=dev)
        self.agent_pose = torch.zeros(B, A, Fr, 3, dtype=f64, device=dev)
        self.agent_velocity = torch.zeros(B, A, Fr, 2, dtype=f64, device=dev)
        self.agent_present = torch.zeros(B, A, Fr, dtype=torch.bool, device=dev)
        self.contacted = torch.zeros(B, A, dtype=torch.bool, device=dev)
        self.step_terms = {k: torch.zeros(B, K, dtype=f64, device=dev) for k in (*STEP_TERMS, "reward")}
        self.plans = torch.zeros(B, K, schema.NUM_POSES, 3, dtype=torch.float32, device=dev)
        self.oncoming = torch.zeros(B, Fr, dtype=torch.bool, device=dev)
        self.center = torch.zeros(B, Fr, 2, dtype=f64, device=dev)
        self.route_s = torch.zeros(B, Fr, dtype=f64, device=dev)
        self.overspeed = torch.zeros(B, dtype=f64, device=dev)
        self.terminated = torch.zeros(B, dtype=torch.bool, device=dev)
        self.truncated = torch.zeros(B, dtype=torch.bool, device=dev)
        self.invalid = torch.zeros(B, dtype=torch.bool, device=dev)
        self.end_reason = torch.zeros(B, dtype=torch.int64, device=dev)
        self.images = torch.zeros(B, 2, 3, H, W, dtype=torch.uint8, device=dev)
        self.command = torch.zeros(B, dtype=torch.int64, device=dev)
        self.agent_state = agent_model.initial_state(self.batch, self.row_scenario)

    @property
    def done(self) -> Tensor:
        """Rows whose episode has ended ``[B]``."""
        return self.terminated | self.truncated

    def reset(self, rows: Tensor | None = None) -> None:
        """Restart the episodes of ``rows`` (bool ``[B]``; default all) from their scenario's start."""
        mask = (
            torch.ones(self.num_rows, dtype=torch.bool, device=self.device)
            if rows is None
            else torch.as_tensor(rows, device=self.device).reshape(-1).bool()
        )
        idx = mask.nonzero().flatten()
        if idx.numel() == 0:
            return None
        scn = self.row_scenario[idx]
        b = self.batch
        self.frame[idx] = 0
        self.steps[idx] = 0
        self.ego[idx] = 0.0
        self.ego[idx, 0] = initial_state(
            b.ego_pose[scn, -1],
            b.ego_velocity_mps[scn, -1],
            b.ego_acceleration_mps2[scn, -1],
            b.ego_steering_rad[scn, -1],
        )
        self.agent_state.assign(idx, agent_model.initial_state(b, scn))
        zero = torch.zeros_like(idx)
        pose, vel, present = agent_model.agents_at(b, scn, zero, None)
        self.agent_pose[idx] = 0.0
        self.agent_velocity[idx] = 0.0
        self.agent_present[idx] = False
        self.agent_pose[idx, :, 0], self.agent_velocity[idx, :, 0], self.agent_present[idx, :, 0] = (
            pose,
            vel,
            present,
        )
        self.contacted[idx] = False
        for v in self.step_terms.values():
            v[idx] = 0.0
        self.plans[idx] = 0.0
        self.oncoming[idx] = False
        local = self.ego[idx, 0:1, :2] - b.origin[scn][:, None]
        self.route_s[idx] = 0.0
        self.route_s[idx, 0] = polyline_project(
            local, scn, b.route_local, b.route_valid, index=b.route_index
        )[:, 0]
        self.center[idx] = 0.0
        self.center[idx, 0] = M.center_steps(torch.cat([local, self.ego[idx, 0:1, 2:]], -1))[0][:, 0]
        self.overspeed[idx] = 0.0
        for flag in (self.terminated, self.truncated, self.invalid):
            flag[idx] = False
        self.end_reason[idx] = EndReason.RUNNING
        self.command[idx] = b.command[scn]
        if self.renderer is not None:
            past = torch.full_like(idx, -round(schema.EGO_HISTORY_INTERVAL_S / DT_S))
            self.images[idx, 0] = self._render(idx, b.ego_pose[scn, -2], past)
            self.images[idx, 1] = self._render(idx, b.ego_pose[scn, -1], zero)
        return None

    # ----------------------------------------------------------------------------------------------
    def current_state(self) -> Tensor:
        """Each row's current ego state ``[B, 11]`` (global, `StateIndex` columns)."""
        return self.ego[torch.arange(self.num_rows, device=self.device), self.frame]

    def observation(self) -> dict[str, Tensor]:
        """What the policy sees now: camera frames, ego velocity and acceleration (body frame), command
        (copies: later steps do not change them)."""
        state = self.current_state()
        v = state[:, StateIndex.VELOCITY_X]
        first = self.frame == 0
        acc_y = torch.where(
            first, state[:, StateIndex.ACCELERATION_Y], v * state[:, StateIndex.ANGULAR_VELOCITY]
        )
        return {
            "image": self.images.clone(),
            "velocity_mps": torch.stack([v, state[:, StateIndex.VELOCITY_Y]], -1),
            "acceleration_mps2": torch.stack([state[:, StateIndex.ACCELERATION_X], acc_y], -1),
            "command": self.command.clone(),
        }

    def _render(self, idx: Tensor, ego_pose: Tensor, frame: Tensor) -> Tensor:
        """Camera frames ``[n, 3, H, W]`` of rows ``idx`` at ``ego_pose [n, 3]`` and 10 Hz ``frame [n]``
        (frames before 0: the agents of frame 0 moved back at constant velocity)."""
        scn = self.row_scenario[idx]
        if bool((frame < 0).any()):
            pose, vel, present = agent_model.agents_at(self.batch, scn, frame.clamp(min=0), None)
            pose = pose.clone()
            pose[..., :2] = pose[..., :2] + (frame.clamp(max=0).to(pose.dtype) * DT_S)[:, None, None] * vel
        else:
            pose = self.agent_pose[idx, :, frame]
            present = self.agent_present[idx, :, frame]
        rgb, _ = self.renderer.render(scn, ego_pose, pose, present)
        return rgb

    # ----------------------------------------------------------------------------------------------
    def _check_action(self, action: object) -> tuple[Tensor, Tensor]:
        """The action as float64 ``[B, 8, 3]`` and the rows it is invalid for (NaN/inf, or a wrong shape:
        then every row)."""
        B = self.num_rows
        shape = (B, schema.NUM_POSES, 3)
        if not isinstance(action, Tensor) or tuple(action.shape) != shape or not action.is_floating_point():
            got = tuple(action.shape) if isinstance(action, Tensor) else type(action).__name__
            warnings.warn(
                f"ClosedLoopWorld.step: the action has shape/type {got}, expected a float tensor "
                f"{shape} (8 poses x, y, heading in the rear-axle frame); every running episode "
                "ends as invalid",
                RuntimeWarning,
                stacklevel=3,
            )
            return torch.zeros(shape, dtype=torch.float64, device=self.device), torch.ones(
                B, dtype=torch.bool, device=self.device
            )
        action = action.to(device=self.device, dtype=torch.float64)
        bad = ~torch.isfinite(action).flatten(1).all(-1)
        return torch.where(bad[:, None, None], torch.zeros_like(action), action), bad

    def step(self, action: Tensor) -> dict[str, Tensor]:
        """Execute one replanning step of every running row; rows already done stay as they are.

        Returns ``reward`` [B] (0 for rows not running), the per-step terms of `STEP_TERMS` [B], ``done``,
        ``terminated``, ``truncated``, ``invalid`` bool [B], ``end_reason`` int64 [B] (`EndReason`) and
        ``stepped`` bool [B] (the rows this call moved).
        """
        action, bad = self._check_action(action)
        running = ~self.done
        B = self.num_rows
        out = {k: torch.zeros(B, dtype=torch.float64, device=self.device) for k in ("reward", *STEP_TERMS)}
        stepped = running.clone()
        # invalid rows end here with reward 0
        newly_bad = running & bad
        self._end(newly_bad, EndReason.INVALID_ACTION, invalid=True)
        idx = (running & ~bad).nonzero().flatten()
        if idx.numel():
            self._step_rows(idx, action[idx], out)
        out.update(
            done=self.done.clone(),
            terminated=self.terminated.clone(),
            truncated=self.truncated.clone(),
            invalid=self.invalid.clone(),
            end_reason=self.end_reason.clone(),
            stepped=stepped,
        )
        return out

    def _end(
        self, rows: Tensor, reason: EndReason, *, invalid: bool = False, truncated: bool = False
    ) -> None:
        rows = rows & ~self.done
        if truncated:
            self.truncated |= rows
        else:
            self.terminated |= rows
        if invalid:
            self.invalid |= rows
        self.end_reason = torch.where(rows, torch.full_like(self.end_reason, int(reason)), self.end_reason)

    def track(self, idx: Tensor, action: Tensor) -> Tensor:
        """The tracker's simulation ``[n, 41, 11]`` (global) of trajectories ``action [n, 8, 3]`` from rows
        ``idx``' current states: what the scorer simulates, on its clock (the scenario's t0 plus the
        row's time). Its first `substeps` states are what a step executes."""
        k = self.frame[idx]
        cur = self.ego[idx, k]  # [n, 11]
        t_us = self.batch.t0_us[self.row_scenario[idx]] + k * _US_PER_FRAME
        ref = resample_grouped(
            action.to(torch.float64), cur[:, :3], schema.POSE_INTERVAL_S, t_us
        )  # [n, 41, 3]
        return simulate(ref, cur)

    def _step_rows(self, idx: Tensor, action: Tensor, out: dict[str, Tensor]) -> None:
        b, W = self.batch, self.substeps
        scn = self.row_scenario[idx]
        k = self.frame[idx]
        n = idx.numel()
        cur = self.ego[idx, k]  # [n, 11]
        plan_states = self.track(idx, action)  # [n, 41, 11]
        finite = torch.isfinite(plan_states).flatten(1).all(-1)
        if not bool(finite.all()):  # an untrackable trajectory: that row ends as invalid
            bad_rows = torch.zeros(self.num_rows, dtype=torch.bool, device=self.device)
            bad_rows[idx[~finite]] = True
            self._end(bad_rows, EndReason.INVALID_ACTION, invalid=True)
            keep = finite.nonzero().flatten()
            idx, action, plan_states, scn, k, cur = (
                idx[keep],
                action[keep],
                plan_states[keep],
                scn[keep],
                k[keep],
                cur[keep],
            )
            n = idx.numel()
            if n == 0:
                return
        executed = plan_states[:, 1 : W + 1]  # [n, W, 11]
        frames = k[:, None] + torch.arange(1, W + 1, device=self.device)  # [n, W]
        rows = idx[:, None].expand(n, W)
        self.ego[rows, frames] = executed
        self.plans[idx, self.steps[idx]] = action.to(torch.float32)
        # agents over the executed frames
        state = self.agent_state
        sub = agent_model.AgentState(
            state.s_m[idx], state.v_mps[idx], state.on_plan[idx], state.speed_deficit_mps[idx]
        )
        for j in range(W):
            fj = k + j
            if self.reactive:
                boxes = (
                    self.agent_pose[idx, :, fj],
                    self.agent_velocity[idx, :, fj],
                    self.agent_present[idx, :, fj],
                )
                ego_j = plan_states[:, j]
                sub = agent_model.step_reactive(b, scn, fj, sub, boxes, ego_j)
                pose, vel, present = agent_model.agents_at(b, scn, fj + 1, sub)
            else:
                pose, vel, present = agent_model.agents_at(b, scn, fj + 1, None)
            self.agent_pose[idx, :, fj + 1] = pose
            self.agent_velocity[idx, :, fj + 1] = vel
            self.agent_present[idx, :, fj + 1] = present
        if self.reactive:
            state.assign(idx, sub)
        # checks of the executed states
        origin = b.origin[scn]
        local = executed.clone()
        local[..., :2] = local[..., :2] - origin[:, None]
        a_pose = self.agent_pose[rows, :, frames].transpose(1, 2).clone()  # [n, A, W, 3]
        a_pose[..., :2] = a_pose[..., :2] - origin[:, None, None]
        a_vel = self.agent_velocity[rows, :, frames].transpose(1, 2)
        a_present = self.agent_present[rows, :, frames].transpose(1, 2)
        checks = step_checks(
            local,
            scn,
            self.ctx,
            agent_pose=a_pose,
            agent_velocity=a_vel,
            agent_present=a_present,
            size_m=b.agent_size_m[scn],
            agent_class=b.agent_class[scn],
            contacted=self.contacted[idx],
        )
        self.contacted[idx] |= checks["contact"]
        self.oncoming[rows, frames] = checks["oncoming"]
        self.center[rows, frames] = checks["center"]
        comfort = comfort_fn.comfort_v1(plan_states).all(-1).to(torch.float64)  # the plan's PDM comfort
        s_now = polyline_project(local[:, -1:, :2], scn, b.route_local, b.route_valid, index=b.route_index)[
            :, 0
        ]
        self.route_s[idx[:, None], frames] = s_now[:, None].expand(n, W)
        speed = executed[..., StateIndex.VELOCITY_X]
        self.overspeed[idx] += (speed - b.speed_limit_mps[scn][:, None]).clamp(min=0.0).sum(-1)
        # per-step terms and the reward
        route_len = b.route_length_m[scn]
        s0 = self.route_s[idx, 0]
        before = self.route_s[idx, k] - s0
        rc_before = F.progress_ratio(before, route_len)
        rc_now = F.progress_ratio(s_now - s0, route_len)
        progress = rc_now - rc_before
        K = float(self.max_steps)
        terms = {
            "nc": checks["nc"],
            "dac": checks["dac"],
            "ttc": checks["ttc"],
            "comfort": comfort,
            "progress": progress,
        }
        wsum = sum(REWARD_WEIGHTS.values())
        reward = (
            checks["nc"]
            * checks["dac"]
            * (
                REWARD_WEIGHTS["progress"] * progress * K
                + REWARD_WEIGHTS["ttc"] * checks["ttc"]
                + REWARD_WEIGHTS["comfort"] * comfort
            )
            / wsum
            / K
        )
        step_no = self.steps[idx]
        for name, value in terms.items():
            self.step_terms[name][idx, step_no] = value
            out[name][idx] = value
        self.step_terms["reward"][idx, step_no] = reward
        out["reward"][idx] = reward
        self.frame[idx] = k + W
        self.steps[idx] = step_no + 1
        # what ends an episode
        mask = torch.zeros(self.num_rows, dtype=torch.bool, device=self.device)

        def rows_where(cond: Tensor) -> Tensor:
            m = mask.clone()
            m[idx[cond]] = True
            return m

        self._end(rows_where(checks["nc"] < 1.0), EndReason.COLLISION)
        self._end(rows_where(checks["dac"] < 1.0), EndReason.OFFROAD)
        completed = (s_now - s0 >= route_len) & (route_len >= F.MIN_EXPERT_PROGRESS_M)
        self._end(rows_where(completed), EndReason.ROUTE_COMPLETED)
        self._end(rows_where(self.steps[idx] >= self.max_steps), EndReason.TIME_LIMIT, truncated=True)
        # the command and the camera of the new pose
        self.command[idx] = self._command(scn, s_now)
        if self.renderer is not None:
            self.images[idx, 0] = self._past_frame(idx)
            self.images[idx, 1] = self._render(idx, executed[:, -1, :3], k + W)

    def _past_frame(self, idx: Tensor) -> Tensor:
        """The frame 0.5 s before now: the last current frame when a step is 0.5 s, else rendered."""
        back = round(schema.EGO_HISTORY_INTERVAL_S / DT_S)
        if self.substeps == back:
            return self.images[idx, 1].clone()
        f = self.frame[idx] - back
        scn = self.row_scenario[idx]
        ar = torch.arange(idx.numel(), device=self.device)
        pose = torch.where(
            (f >= 0)[:, None], self.ego[idx[ar], f.clamp(min=0), :3], self.batch.ego_pose[scn, -2]
        )
        return self._render(idx, pose, f.clamp(min=0))

    def _command(self, scn: Tensor, s_m: Tensor) -> Tensor:
        b = self.batch
        query = torch.stack([s_m, s_m + _COMMAND_LOOKAHEAD_M], -1)  # [n, 2]
        first, last, offset, length = (x[scn] for x in b.route_path)
        _, heading = F.path_interp(
            b.paths.key, b.paths.xy, b.paths.heading, first, last, offset, length, query
        )
        turn = heading[:, 1] - heading[:, 0]
        command = torch.full_like(scn, int(schema.Command.STRAIGHT))
        command = torch.where(
            turn > _COMMAND_TURN_RAD, torch.full_like(command, int(schema.Command.LEFT)), command
        )
        return torch.where(
            turn < -_COMMAND_TURN_RAD, torch.full_like(command, int(schema.Command.RIGHT)), command
        )

    # ----------------------------------------------------------------------------------------------
    def progress_m(self) -> Tensor:
        """Each row's progress along its route so far ``[B]`` (rear axle, metres)."""
        ar = torch.arange(self.num_rows, device=self.device)
        return self.route_s[ar, self.frame] - self.route_s[:, 0]

    def scores(self) -> dict[str, Tensor]:
        """The episode scores of every row so far (final once the row is done), float64 ``[B]`` each."""
        K = self.max_steps
        steps = self.steps
        valid = torch.arange(K, device=self.device) < steps[:, None]
        terms = self.step_terms

        def worst(name: str) -> Tensor:
            return torch.where(valid, terms[name], torch.ones_like(terms[name])).amin(-1)

        nc, dac, ttc = worst("nc"), worst("dac"), worst("ttc")
        ar = torch.arange(self.num_frames, device=self.device)
        executed = ar[None] <= self.frame[:, None]  # [B, F]
        step_m = torch.zeros_like(self.route_s)
        step_m[:, 1:] = torch.linalg.vector_norm(self.center[:, 1:] - self.center[:, :-1], dim=-1)
        step_m = torch.where(executed, step_m, torch.zeros_like(step_m))
        ddc = M.driving_direction(step_m, self.oncoming & executed)
        route_len = self.batch.route_length_m[self.row_scenario]
        ep = F.progress_ratio(self.progress_m(), route_len)
        making_progress = (ep >= F.MAKING_PROGRESS_RATIO).to(torch.float64)
        slc = F.speed_limit_compliance(self.overspeed, self.frame)
        comfort = self._episode_comfort()
        parts = {
            "nc": nc,
            "dac": dac,
            "ddc": ddc,
            "making_progress": making_progress,
            "ep": ep,
            "ttc": ttc,
            "speed_limit": slc,
            "comfort": comfort,
        }
        cls = F.closed_loop_score(parts)
        hd = F.hd_score(terms["nc"], terms["dac"], terms["ttc"], terms["comfort"], steps, ep)
        invalid = self.invalid.to(torch.float64)
        out = {
            **parts,
            "cls": cls * (1 - invalid),
            "route_completion": ep,
            "hd_score": hd * (1 - invalid),
            "collision": (nc < 1).to(torch.float64),
            "offroad": (dac < 1).to(torch.float64),
            "invalid": invalid,
        }
        return {k: out[k] for k in SCORE_KEYS} | {
            "steps": steps.to(torch.float64),
            "progress_m": self.progress_m(),
        }

    def _episode_comfort(self) -> Tensor:
        """nuPlan-style comfort of each row's executed states (the six PDM v2 checks: windows 8 / 15)."""
        out = torch.ones(self.num_rows, dtype=torch.float64, device=self.device)
        for f in torch.unique(self.frame).tolist():
            if f < 5:
                continue
            rows = (self.frame == f).nonzero().flatten()
            flags = comfort_fn.comfort_v2_flags(self.ego[rows, : f + 1])
            out[rows] = flags.all(-1).to(torch.float64)
        return out

    # ----------------------------------------------------------------------------------------------
    _STATE = (
        "frame",
        "steps",
        "ego",
        "agent_pose",
        "agent_velocity",
        "agent_present",
        "contacted",
        "plans",
        "oncoming",
        "center",
        "route_s",
        "overspeed",
        "terminated",
        "truncated",
        "invalid",
        "end_reason",
        "images",
        "command",
    )

    def state_dict(self) -> dict[str, object]:
        """Everything that changes during episodes (the scenarios are rebuilt from their seeds)."""
        state = {name: getattr(self, name).clone() for name in self._STATE}
        state["step_terms"] = {k: v.clone() for k, v in self.step_terms.items()}
        state["agent_state"] = {
            f: getattr(self.agent_state, f).clone() for f in ("s_m", "v_mps", "on_plan", "speed_deficit_mps")
        }
        state["identity"] = self.identity()
        return state

    def identity(self) -> dict[str, object]:
        return {
            "tokens": [sc.token for sc in self.scenarios],
            "rows": self.row_scenario.tolist(),
            "reactive": self.reactive,
            "replan_interval_s": self.replan_interval_s,
            "duration_s": self.duration_s,
            "image_hw": self.image_hw,
        }

    def load_state_dict(self, state: dict[str, object]) -> None:
        """Resume episodes saved by `state_dict` (same scenarios, rows and settings, or a ValueError)."""
        mine, theirs = self.identity(), state.get("identity")
        if theirs != mine:
            diff = sorted(k for k in mine if not isinstance(theirs, dict) or theirs.get(k) != mine[k])
            raise ValueError(
                f"the saved world state is of another world (differs in {diff}); rebuild the world "
                "with the same scenarios, rows, reactive, replan_interval_s and image_hw"
            )
        for name in self._STATE:
            getattr(self, name).copy_(state[name])
        for k, v in state["step_terms"].items():
            self.step_terms[k].copy_(v)
        for f, v in state["agent_state"].items():
            getattr(self.agent_state, f).copy_(v)
