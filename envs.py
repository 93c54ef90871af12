"""The four multi-robot manipulation tasks of CLAS (Aljalbout et al., L4DC 2023) as gymnasium envs.

    import gymnasium as gym, envs
    env = gym.make("dual-arm-lift")                               # registered on `import envs`
    env = gym.make("four-arm-lift", force_range=(300.0, 350.0))   # with the robustness disturbance
    env.unwrapped.layout                                           # o_i, o_c and u_i slices per agent

| id                     | robots (control)                           | o_c                          | reward         |
| dual-arm-peg-in-hole   | 2 Panda (joint velocity)                   | peg and hole poses, distance | robosuite's    |
| dual-arm-lift          | 2 Panda (joint velocity), handles attached | pot pose                     | lift (paper)   |
| four-arm-lift          | 4 Panda (joint velocity), handles attached | pot pose                     | lift (paper)   |
| dual-arm-lift-asym     | Panda (joint velocity) + Sawyer (OSC pose) | pot pose                     | lift (paper)   |

Every task: robosuite 1.5 on MuJoCo 3, control at 20 Hz, 500-step episodes (truncation only: the
tasks never terminate), no cameras in the observation, actions in [-1, 1]. The flat observation is
[o_1, ..., o_N, o_c]; o_i is robot i's joint positions, joint velocities and end-effector pose
(world-frame position, quaternion x-y-z-w), o_c the task objects. The flat action is [u_1, ..., u_N].
All randomness (initial joints, pot placement, disturbance) is drawn from the env's `np_random`, so
`reset(seed=k)` fixes the whole episode for given actions.

The robosuite side lives in robosuite_tasks.py (and its robosuite 1.5.2 workaround in robosuite_fix.py):
the ids are registered here with string entry points, so robosuite and MuJoCo load only when `gym.make`
builds a robosuite task. robosuite_tasks.py imports this module, never the reverse: its classes
(`RobosuiteTask`, `PegInHole`, ...) are `robosuite_tasks.X`.
"""

from __future__ import annotations

from dataclasses import dataclass

import gymnasium as gym
import numpy as np

TASK_IDS = ("dual-arm-peg-in-hole", "dual-arm-lift", "four-arm-lift", "dual-arm-lift-asym")
CONTROL_FREQ = 20  # Hz, as the paper (robosuite's default)
HORIZON = 500  # steps per episode: the paper's maximum return is 500
FORCE_WINDOW = (10, 100)  # control steps (inclusive) during which the disturbance acts, paper §Results
PAPER_FORCE_RANGES = (
    (0.0, 50.0),
    (50.0, 100.0),
    (100.0, 150.0),
    (150.0, 200.0),
    (200.0, 250.0),
    (250.0, 300.0),
    (300.0, 350.0),
)  # N, the robustness table

# Lift reward constants (paper appendix, eq. reward).
LIFT_OFFSET = 0.05  # m: r_lift = max(d - 0.05, 0)
SUCCESS_HEIGHT = 0.35  # m: above it the pot counts as lifted
MAX_TILT_DEG = 10.0  # r_dir = 1 iff the pot's z axis is within 10 degrees of the world z axis
POT_DENSITY_FOUR_ARM = 30000.0  # kg/m^3, 30x robosuite's: two arms cannot lift it past SUCCESS_HEIGHT (docs/tasks.md)

# robosuite's own tasks with the settings of its published SAC benchmark (shared/reference/README.md): id -> kwargs.
STOCK_IDS = {
    "robosuite-TwoArmPegInHole-PandaPanda-OSC_POSE": {"env_name": "TwoArmPegInHole", "robots": ("Panda", "Panda")},
    "robosuite-Lift-Panda-OSC_POSE": {"env_name": "Lift", "robots": ("Panda",)},
}

# The toy task: any script learns it in seconds (tests/test_learning.py); multi-agent, with a layout.
TOY_IDS = ("cooperative-bar",)
MULTI_AGENT_IDS = TASK_IDS + TOY_IDS  # the ids whose env has a `layout`, for the multi-agent scripts


# ---------------------------------------------------------------------------------------------
# Lift reward (paper appendix, eq. reward)
# ---------------------------------------------------------------------------------------------
def lift_reward(d: float, cos_tilt: float) -> tuple[float, dict]:
    """Per-step lift reward from the pot's bottom height `d` (m) and the cosine of its tilt.

    The paper prints the lower branch as (10 r_dir + r_lift) / 3: read literally, a level pot
    resting on the table would earn 3.3 per step, contradicting the stated maximum of 500 per
    500-step episode. The product 10 r_dir r_lift / 3 (robosuite's TwoArmLift shape) is continuous
    at d = 0.35 (10 * 0.30 / 3 = 1) and caps the step reward at 1; that is what we implement.
    """
    r_lift = max(d - LIFT_OFFSET, 0.0)
    r_dir = 1.0 if cos_tilt >= np.cos(np.deg2rad(MAX_TILT_DEG)) else 0.0
    reward = r_dir if d > SUCCESS_HEIGHT else 10.0 * r_dir * r_lift / 3.0
    success = bool(d > SUCCESS_HEIGHT and r_dir == 1.0)
    return reward, {"r_lift": r_lift, "r_dir": r_dir, "pot_height": d, "cos_tilt": cos_tilt, "success": success}


# ---------------------------------------------------------------------------------------------
# Agents' layout: which slices of the flat observation and action are whose
# ---------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Agent:
    """One robot = one agent: its own observation slice o_i and action slice u_i."""

    robot: str
    obs: slice
    act: slice


@dataclass(frozen=True)
class Layout:
    """Where each agent's o_i and u_i and the shared o_c sit in the flat observation and action."""

    agents: tuple[Agent, ...]
    shared_obs: slice

    @property
    def n_agents(self) -> int:
        return len(self.agents)


# ---------------------------------------------------------------------------------------------
# A cooperative toy task in pure numpy: the algorithms' cheapest learning check
# ---------------------------------------------------------------------------------------------
class CooperativeBar(gym.Env):
    """N agents hold the ends of a bar (N = 2) or the corners of a frame, in the plane.

    Agent i moves its point p_i by `speed` u_i per step (u_i in [-1, 1]^2, p_i kept in [-1, 1]^2).
    The team's reward per step is minus the distance of the points' centre c from the goal g,
    minus how far the points' mean distance from c is off `radius` (the bar's half-length):

        r = -||c - g|| - |mean_i ||p_i - c|| - radius|

    Moving the centre takes every agent (one point alone moves it by 1/N of its own motion) and
    doing so without a penalty takes them in step: a random policy earns about -0.7 per step.
    The episode terminates when both terms are below `tolerance` (a true terminal state: the
    bootstrap stops there), and is truncated after `max_episode_steps`. Layout: o_i = p_i,
    o_c = (g, c); u_i = agent i's two numbers. Resets draw every p_i and g uniformly from
    [-0.5, 0.5]^2 from the env's own generator.
    """

    metadata = {"render_modes": []}

    def __init__(self, n_agents: int = 2, speed: float = 0.1, radius: float = 0.25, tolerance: float = 0.05):
        if n_agents < 2:
            raise ValueError(f"n_agents must be at least 2 (a cooperative task), got {n_agents}")
        self.n_agents, self.speed, self.radius, self.tolerance = n_agents, speed, radius, tolerance
        agents = tuple(Agent(f"point{i}", slice(2 * i, 2 * i + 2), slice(2 * i, 2 * i + 2)) for i in range(n_agents))
        self.layout = Layout(agents, slice(2 * n_agents, 2 * n_agents + 4))
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (2 * n_agents + 4,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2 * n_agents,), np.float32)

    def _terms(self):
        centre = self.points.mean(0)
        goal_distance = float(np.linalg.norm(centre - self.goal))
        shape_error = float(abs(np.linalg.norm(self.points - centre, axis=1).mean() - self.radius))
        success = goal_distance < self.tolerance and shape_error < self.tolerance
        return centre, {"goal_distance": goal_distance, "shape_error": shape_error, "success": success}

    def _observe(self, centre):
        return np.concatenate([self.points.ravel(), self.goal, centre]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        self.points = self.np_random.uniform(-0.5, 0.5, (self.n_agents, 2))
        self.goal = self.np_random.uniform(-0.5, 0.5, 2)
        centre, info = self._terms()
        return self._observe(centre), info

    def step(self, action):
        action = np.clip(np.asarray(action, dtype=np.float64).reshape(self.n_agents, 2), -1.0, 1.0)
        self.points = np.clip(self.points + self.speed * action, -1.0, 1.0)
        centre, info = self._terms()
        reward = -info["goal_distance"] - info["shape_error"]
        return self._observe(centre), reward, info["success"], False, info


# ---------------------------------------------------------------------------------------------
# Registration: string entry points, so a task's module is imported only when it is made
# ---------------------------------------------------------------------------------------------
if "cooperative-bar" not in gym.registry:
    gym.register(id="cooperative-bar", entry_point="envs:CooperativeBar", max_episode_steps=50)
for _task in TASK_IDS:
    if _task not in gym.registry:
        gym.register(id=_task, entry_point="robosuite_tasks:RobosuiteTask", kwargs={"task": _task}, max_episode_steps=HORIZON)
for _id, _kwargs in {**STOCK_IDS, "robosuite-stock": {}}.items():
    if _id not in gym.registry:
        gym.register(id=_id, entry_point="robosuite_tasks:StockRobosuite", kwargs=_kwargs, max_episode_steps=HORIZON)
