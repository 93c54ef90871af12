"""The robosuite side of envs.py: the four tasks' robosuite environments and their gymnasium wrappers.

`gym.make(task_id)` imports this module (the ids are registered by `import envs` with string entry points),
so robosuite and MuJoCo load only when a robosuite task is made. The tasks follow robosuite's own structure
(`_load_model`, `_setup_references`, `_reset_internal`, `reward`) and the paper's §Environments:
peg-in-hole (`PegInHole`), the two-arm lifts (`AttachedTwoArmLift`), the four-arm lift (`FourArmLift` with
`FourHandlePot`); `RobosuiteTask` is the gymnasium env of each (layout, disturbance, lean step) and
`StockRobosuite` robosuite's own tasks for sac_single.py. The joint-velocity arms use robosuite_fix.py's
controller until robosuite ships its fix.
"""

from __future__ import annotations

import gymnasium as gym
import mujoco
import numpy as np
import robosuite
from robosuite.controllers.parts.controller_factory import load_part_controller_config
from robosuite.environments.manipulation.manipulation_env import ManipulationEnv
from robosuite.environments.manipulation.two_arm_lift import TwoArmLift
from robosuite.environments.manipulation.two_arm_peg_in_hole import TwoArmPegInHole
from robosuite.models.arenas import TableArena
from robosuite.models.objects import PotWithHandlesObject
from robosuite.models.tasks import ManipulationTask
from robosuite.utils import transform_utils as T
from robosuite.utils.control_utils import nullspace_torques, opspace_matrices, orientation_error
from robosuite.utils.mjcf_utils import add_to_dict, array_to_string, find_elements, get_size, new_element
from robosuite.utils.placement_samplers import UniformRandomSampler

from envs import CONTROL_FREQ, FORCE_WINDOW, HORIZON, POT_DENSITY_FOUR_ARM, TASK_IDS, Agent, Layout, lift_reward
from robosuite_fix import FixedJointVelocityComposite

_COMPOSITE = FixedJointVelocityComposite.name  # robosuite's "BASIC" once robosuite_fix.py can go


def _controller_config(part: str) -> dict:
    """A composite controller config: the arm ("right") under the part controller `part`."""
    return {"type": _COMPOSITE, "body_parts": {"right": load_part_controller_config(default_controller=part)}}


# ---------------------------------------------------------------------------------------------
# robosuite tasks (robosuite's structure: _load_model, _setup_references, _reset_internal, reward)
# ---------------------------------------------------------------------------------------------
class PegInHole(TwoArmPegInHole):
    """robosuite's TwoArmPegInHole (peg on robot 0, hole on robot 1) with its shaped reward's terms.

    robosuite draws the peg's radius when it builds the model, so only a hard reset (a rebuild, 0.7 s)
    gives each episode its own radius. A soft reset here draws it the same way instead (the same two
    draws from the same generator, before the joints' noise) and writes it into the compiled model:
    the peg's geom sizes and bounds, its body's mass and inertia, then MuJoCo's derived constants
    (`mj_setConst`). tests/test_envs.py checks the model against a rebuilt one and the trajectories.
    """

    def __init__(self, **kwargs):
        self.reward_terms = {}
        super().__init__(gripper_types=None, reward_shaping=True, reward_scale=1.0, **kwargs)

    def reset(self):
        if not self.hard_reset:
            self._redraw_peg()
        return super().reset()

    def _redraw_peg(self):
        # as robosuite's _load_model -> CylinderObject(size_min=(r0, L), size_max=(r1, L), rng=self.rng)
        radius, half_length = get_size(
            None,
            (self.peg_radius[1], self.peg_length),
            (self.peg_radius[0], self.peg_length),
            [0.07, 0.07],
            [0.03, 0.03],
            rng=self.rng,
        )
        self.peg.size = np.array([radius, half_length])
        model = self.sim.model._model
        body = self.peg_body_id
        geoms = np.flatnonzero(model.geom_bodyid == body)
        model.geom_size[geoms, 0] = radius
        model.geom_rbound[geoms] = np.hypot(radius, half_length)
        model.geom_aabb[geoms, 3:5] = radius
        nodes = slice(model.body_bvhadr[body], model.body_bvhadr[body] + model.body_bvhnum[body])
        model.bvh_aabb[nodes, 3:5] = radius  # the body's bounding-volume tree: its geoms share one box
        # a solid cylinder of the collision geom's density (robosuite's CylinderObject: 1000 kg/m^3 by default)
        mass = self.peg.density * np.pi * radius**2 * 2 * half_length
        model.body_mass[body] = mass
        model.body_inertia[body] = [mass * (3 * radius**2 + (2 * half_length) ** 2) / 12] * 2 + [mass * radius**2 / 2]
        mujoco.mj_setConst(model, mujoco.MjData(model))  # subtree masses, dof_M0, invweights, actuator_acc0, ...

    def shared_observation(self) -> np.ndarray:
        """o_c: peg and hole poses (position, quaternion x-y-z-w), the peg-to-hole vector and its length."""
        peg, hole = self.sim.data.body_xpos[self.peg_body_id], self.sim.data.body_xpos[self.hole_body_id]
        peg_quat = T.convert_quat(self.sim.data.body_xquat[self.peg_body_id], to="xyzw")
        hole_quat = T.convert_quat(self.sim.data.body_xquat[self.hole_body_id], to="xyzw")
        return np.concatenate([peg, peg_quat, hole, hole_quat, hole - peg, [np.linalg.norm(hole - peg)]])

    def reward(self, action=None):
        reward = super().reward(action)  # (reach + perpendicular + parallel + alignment + success) / 5
        t, d, cos = self._compute_orientation()
        dist = np.linalg.norm(self.sim.data.body_xpos[self.peg_body_id] - self.sim.data.body_xpos[self.hole_body_id])
        self.reward_terms = {
            "reach": 1 - np.tanh(dist),
            "perpendicular": 1 - np.tanh(d),
            "parallel": 1 - np.tanh(abs(t)),
            "alignment": cos,
            "success": bool(self._check_success()),
        }
        return reward


class _AttachedPot:
    """Mixin for the lift tasks: each end-effector joined to its pot handle by a ball joint.

    At model build time a `connect` equality (position fixed, rotation free: the paper's
    "distance constraint") is added per robot between its gripper's grip site and its handle's
    site, inactive, plus contact exclusions between the pot and the robot's last links (their
    collision geoms intersect the handle bar and would fight the constraint). At reset each arm
    is moved by inverse kinematics so that the grip site sits on the handle, then the
    constraints are switched on. Needs `self.pot` with sites `handle{i}` for robot i.
    """

    # The fewest links and the stiffest constraint that keep the grip site on its handle (docs/tasks.md).
    EXCLUDED_LINKS = 2  # the end-effector body and its parent (right_hand and link7 on a Panda)
    SOLREF = "0.005 1"  # constraint time constant 5 ms (MuJoCo's default 20 ms lets the handle drift)

    def _attach_handles_in_model(self):
        equality, contact = self.model.equality, self.model.contact
        parents = {child: parent for parent in self.model.worldbody.iter() for child in parent}
        for i, robot in enumerate(self.robots):
            grip_site = robot.gripper["right"].important_sites["grip_site"]
            handle_site = self.pot.important_sites[f"handle{i}"]
            equality.append(
                new_element(
                    "connect", name=f"attach{i}", site1=grip_site, site2=handle_site, active="false", solref=self.SOLREF
                )
            )
            body = find_elements(
                self.model.worldbody, "body", {"name": robot.robot_model.eef_name["right"]}, return_first=True
            )
            for _ in range(self.EXCLUDED_LINKS):
                contact.append(new_element("exclude", name=None, body1=self.pot.root_body, body2=body.get("name")))
                body = parents[body]

    def _attach_handles_at_reset(self):
        """Move each arm's grip site onto its handle (damped least squares), then weld."""
        model, data = self.sim.model._model, self.sim.data._data
        scratch = mujoco.MjData(model)
        scratch.qpos[:] = data.qpos
        for i, robot in enumerate(self.robots):
            q_idx = np.array(robot._ref_joint_pos_indexes)
            v_idx = np.array(robot._ref_joint_vel_indexes)
            site = self.sim.model.site_name2id(robot.gripper["right"].important_sites["grip_site"])
            handle = self.sim.model.site_name2id(self.pot.important_sites[f"handle{i}"])
            jac = np.zeros((3, model.nv))
            for _ in range(100):
                mujoco.mj_kinematics(model, scratch)
                mujoco.mj_comPos(model, scratch)  # mj_jacSite needs the com-based dofs
                err = scratch.site_xpos[handle] - scratch.site_xpos[site]
                if np.linalg.norm(err) < 1e-4:
                    break
                mujoco.mj_jacSite(model, scratch, jac, None, site)
                J = jac[:, v_idx]
                scratch.qpos[q_idx] += J.T @ np.linalg.solve(J @ J.T + 1e-4 * np.eye(3), err)
            else:
                raise RuntimeError(f"IK did not reach handle{i} (error {np.linalg.norm(err):.4f} m)")
            data.qpos[q_idx] = scratch.qpos[q_idx]
            data.qvel[v_idx] = 0.0
            for controller in robot.composite_controller.part_controllers.values():
                controller.update_initial_joints(data.qpos[q_idx])
        eq_ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_EQUALITY, f"attach{i}") for i in range(len(self.robots))]
        data.eq_active[eq_ids] = 1
        self.sim.forward()

    # -- state of the pot -------------------------------------------------------------------
    def _setup_references(self):
        super()._setup_references()  # the robosuite env's own references (the mixin comes first in the MRO)
        self.pot_body_id = self.sim.model.body_name2id(self.pot.root_body)
        self.pot_center_id = self.sim.model.site_name2id(self.pot.important_sites["center"])
        self.table_top_id = self.sim.model.site_name2id("table_top")

    def shared_observation(self) -> np.ndarray:
        """o_c: the pot's pose (position, quaternion x-y-z-w)."""
        quat = T.convert_quat(self.sim.data.body_xquat[self.pot_body_id], to="xyzw")
        return np.concatenate([self.sim.data.body_xpos[self.pot_body_id], quat])

    def pot_height(self) -> float:
        """d: height of the pot's bottom above the table surface (as robosuite's TwoArmLift)."""
        bottom = self.sim.data.site_xpos[self.pot_center_id][2] - self.pot.top_offset[2]
        return float(bottom - self.sim.data.site_xpos[self.table_top_id][2])

    def pot_cos_tilt(self) -> float:
        """cos of the angle between the pot's z axis and the world z axis."""
        return float(self.sim.data.body_xmat[self.pot_body_id][8])

    def reward(self, action=None):
        r, self.reward_terms = lift_reward(self.pot_height(), self.pot_cos_tilt())
        return r

    def _check_success(self):
        return lift_reward(self.pot_height(), self.pot_cos_tilt())[1]["success"]


class AttachedTwoArmLift(_AttachedPot, TwoArmLift):
    """robosuite's TwoArmLift without gripper fingers, both end-effectors attached to the handles."""

    def __init__(self, **kwargs):
        self.reward_terms = {}
        super().__init__(gripper_types=None, **kwargs)

    def _load_model(self):
        super()._load_model()
        self._attach_handles_in_model()

    def _reset_internal(self):
        super()._reset_internal()
        self._attach_handles_at_reset()


class FourHandlePot(PotWithHandlesObject):
    """robosuite's pot with handles 2 and 3 added on its +x and -x sides (0 and 1 stay on +-y)."""

    def _get_geom_attrs(self):
        attrs = super()._get_geom_attrs()
        # Per-geom lists and the object's scalar keys share the dict: set the scalars aside.
        scalars = {k: attrs.pop(k) for k in ("total_size", "name", "locations_relative_to_center", "obj_types", "sites")}
        r, length, width = self.handle_radius, self.handle_length, self.handle_width
        z = self.body_half_size[2] - r
        for i, side in ((2, 1.0), (3, -1.0)):
            center = np.array((side * (self.body_half_size[0] + length), 0.0, z))
            bars = [(f"handle{i}_c", center, (r, width / 2 + r, r))]  # the bar a hand holds
            bars += [
                (f"handle{i}_{s}", (side * (self.body_half_size[0] + length / 2), y * width / 2, z), (length / 2, r, r))
                for y, s in ((-1.0, "-"), (1.0, "+"))
            ]
            for name, pos, size in bars:
                add_to_dict(
                    dic=attrs,
                    geom_types="box",
                    geom_locations=pos,
                    geom_quats=(1, 0, 0, 0),
                    geom_sizes=np.array(size),
                    geom_names=name,
                    geom_rgbas=None,
                    geom_materials="handle0_mat" if self.use_texture else None,
                    geom_frictions=(self.handle_friction, 0.005, 0.0001),
                    density=self.density,
                )
            site = self.get_site_attrib_template()
            site.update(
                {
                    "name": f"handle{i}",
                    "pos": array_to_string(center - side * np.array([0.005, 0, 0])),
                    "size": "0.005",
                    "rgba": self.rgba_handle_0,
                }
            )
            scalars["sites"].append(site)
            self._important_sites[f"handle{i}"] = self.naming_prefix + f"handle{i}"
        scalars["total_size"][0] = scalars["total_size"][1]  # handles now stick out along x too
        attrs.update(scalars)
        return attrs


def _look_at(pos, target) -> dict:
    """MJCF camera pose at `pos` looking at `target` (a MuJoCo camera looks along its -z, y up)."""
    z = np.subtract(pos, target) / np.linalg.norm(np.subtract(pos, target))
    x = np.cross((0.0, 0.0, 1.0), z)
    x /= np.linalg.norm(x)
    quat = T.convert_quat(T.mat2quat(np.column_stack([x, np.cross(z, x), z])), to="wxyz")
    return {"pos": list(pos), "quat": list(quat)}


class FourArmLift(_AttachedPot, ManipulationEnv):
    """Four Pandas around a table, each attached to one handle of a four-handle pot.

    robosuite has no four-arm task; this one is assembled from robosuite's own parts (TableArena,
    robot models, the pot object, UniformRandomSampler, ManipulationTask) the way TwoArmLift is.
    Robot i stands on the side of handle i: 0 and 1 on -y/+y (as TwoArmLift's "opposed"
    configuration), 2 and 3 on -x/+x; the pot is placed rotated by pi like TwoArmLift's.
    """

    BASE_YAWS = (np.pi / 2, -np.pi / 2, 0.0, np.pi)  # robot i faces handle i of the pot rotated by pi

    def __init__(
        self,
        robots,
        pot_density: float = POT_DENSITY_FOUR_ARM,
        table_full_size=(0.8, 0.8, 0.05),
        table_friction=(1.0, 5e-3, 1e-4),
        **kwargs,
    ):
        self.pot_density = pot_density
        self.table_full_size = table_full_size
        self.table_friction = table_friction
        self.table_offset = np.array((0, 0, 0.8))
        self.placement_initializer = None
        self.reward_terms = {}
        super().__init__(robots=robots, gripper_types=None, **kwargs)

    def _check_robot_configuration(self, robots):
        if len(robots) != 4:
            raise ValueError(f"four-arm-lift takes 4 robots, got {len(robots)}: {robots}")

    def _load_model(self):
        super()._load_model()
        for robot, yaw in zip(self.robots, self.BASE_YAWS):
            rot = np.array((0, 0, yaw))
            robot.robot_model.set_base_xpos(
                T.euler2mat(rot) @ np.array(robot.robot_model.base_xpos_offset["table"](self.table_full_size[0]))
            )
            robot.robot_model.set_base_ori(rot)
        arena = TableArena(
            table_full_size=self.table_full_size, table_friction=self.table_friction, table_offset=self.table_offset
        )
        arena.set_origin([0, 0, 0])
        arena.set_camera(camera_name="overview", **_look_at(pos=(1.4, 1.0, 2.2), target=(0.0, 0.0, 0.9)))
        self.pot = FourHandlePot(name="pot", density=self.pot_density)
        self.placement_initializer = UniformRandomSampler(
            name="ObjectSampler",
            mujoco_objects=self.pot,
            x_range=[-0.03, 0.03],
            y_range=[-0.03, 0.03],
            ensure_object_boundary_in_range=False,
            ensure_valid_placement=True,
            reference_pos=self.table_offset,
            rotation=(np.pi - np.pi / 12, np.pi + np.pi / 12),
            rng=self.rng,
        )
        self.model = ManipulationTask(
            mujoco_arena=arena, mujoco_robots=[r.robot_model for r in self.robots], mujoco_objects=self.pot
        )
        self._attach_handles_in_model()

    def _reset_internal(self):
        super()._reset_internal()
        for pos, quat, obj in self.placement_initializer.sample().values():
            self.sim.data.set_joint_qpos(obj.joints[0], np.concatenate([np.array(pos), np.array(quat)]))
        self._attach_handles_at_reset()


# Per task: the robosuite class, its robots, and each robot's arm controller.
_TASKS = {
    "dual-arm-peg-in-hole": (PegInHole, ("Panda", "Panda"), ("JOINT_VELOCITY", "JOINT_VELOCITY")),
    "dual-arm-lift": (AttachedTwoArmLift, ("Panda", "Panda"), ("JOINT_VELOCITY", "JOINT_VELOCITY")),
    "four-arm-lift": (FourArmLift, ("Panda",) * 4, ("JOINT_VELOCITY",) * 4),
    "dual-arm-lift-asym": (AttachedTwoArmLift, ("Panda", "Sawyer"), ("JOINT_VELOCITY", "OSC_POSE")),
}
_CAMERAS = {"four-arm-lift": "overview"}  # robosuite's frontview is blocked by an arm there


# ---------------------------------------------------------------------------------------------
# The lean step and the gymnasium env of each task
# ---------------------------------------------------------------------------------------------
class _LeanJointVelocity:
    """The joint-velocity law of robosuite_fix's `_JointVelocityController`, for all joint-velocity arms at once.

    robosuite runs each arm's controller through `robot.control` at every physics substep, and
    the controller's `update()` recomputes the end-effector Jacobians and the joint-space mass
    matrix there, which the joint-velocity law never reads (most of a stock step). This class
    keeps only what the law needs: per substep, the velocity error from `qvel`, its PID terms
    and the gravity compensation from `qfrc_bias`, clipped to the actuator range, with the
    same operations in the same order, so trajectories match robosuite's bit for bit
    (tests/test_envs.py). State (last error, derivative buffer, integral, saturation) is reset
    with the episode, as robosuite rebuilds its controllers at every reset.
    """

    def __init__(self, robots, action_slices):
        controllers = [r.composite_controller.part_controllers["right"] for r in robots]
        self.action_index = np.concatenate([np.arange(s.start, s.stop) for s in action_slices])
        self.qvel = np.concatenate([c.qvel_index for c in controllers])
        self.ctrl = np.concatenate([r._ref_actuators_indexes_dict["right"] for r in robots])
        cat = lambda name: np.concatenate([np.broadcast_to(getattr(c, name), c.joint_dim) for c in controllers])
        self.kp, self.ki, self.kd = cat("kp"), cat("ki"), cat("kd")
        self.low, self.high = cat("actuator_min"), cat("actuator_max")
        self.in_low, self.in_high, out_low, out_high = cat("input_min"), cat("input_max"), cat("output_min"), cat("output_max")
        self.scale = abs(out_high - out_low) / abs(self.in_high - self.in_low)  # Controller.scale_action
        self.in_mid, self.out_mid = (self.in_high + self.in_low) / 2.0, (out_high + out_low) / 2.0
        limits = [c.velocity_limits if c.velocity_limits is not None else (-np.inf, np.inf) for c in controllers]
        self.vel_low = np.concatenate([np.broadcast_to(lim[0], c.joint_dim) for lim, c in zip(limits, controllers)])
        self.vel_high = np.concatenate([np.broadcast_to(lim[1], c.joint_dim) for lim, c in zip(limits, controllers)])
        assert all(c.use_torque_compensation for c in controllers), "the lean law always adds gravity compensation"
        self.robot_starts = np.cumsum([0] + [c.joint_dim for c in controllers[:-1]])
        self.robot_sizes = np.array([c.joint_dim for c in controllers])
        self.reset()

    def reset(self):
        n = len(self.qvel)
        self.last_err, self.summed_err = np.zeros(n), np.zeros(n)
        self.derr_buf, self.derr_size, self.derr_ptr = np.zeros((5, n)), 0, 4  # robosuite's RingBuffer(length=5)
        self.saturated = np.zeros(n, dtype=bool)

    def goal(self, action) -> np.ndarray:
        """The joint velocities (rad/s) commanded by `action`: robosuite's scale_action, then its limits."""
        u = np.clip(action[self.action_index], self.in_low, self.in_high)
        return np.clip((u - self.in_mid) * self.scale + self.out_mid, self.vel_low, self.vel_high)

    def set_goal(self, action):
        self.goal_vel = self.goal(action)

    def apply(self, data):
        """Writes the arms' torques into `data.ctrl`; call between mj_step1 and mj_step2."""
        err = self.goal_vel - data.qvel[self.qvel]
        derr = err - self.last_err
        self.last_err = err
        self.derr_ptr = (self.derr_ptr + 1) % 5
        self.derr_buf[self.derr_ptr] = derr
        self.derr_size = min(self.derr_size + 1, 5)
        self.summed_err = np.where(self.saturated, self.summed_err, self.summed_err + err)  # anti-windup
        # np.mean's and np.clip's own arithmetic (sum then divide; max then min), without their Python wrappers
        derr_mean = np.add.reduce(self.derr_buf[: self.derr_size], axis=0) / self.derr_size
        torques = self.kp * err + self.ki * self.summed_err + self.kd * derr_mean
        torques = torques + data.qfrc_bias[self.qvel]
        clipped = np.minimum(np.maximum(torques, self.low), self.high)
        self.saturated = np.logical_or.reduceat(clipped != torques, self.robot_starts).repeat(self.robot_sizes)
        data.ctrl[self.ctrl] = clipped


class _LeanOperationalSpace:
    """robosuite's OSC_POSE (`OperationalSpaceController`, default config) for one arm, without `robot.control`.

    robosuite's default OSC_POSE: a delta pose goal in the arm's base frame, set once per control
    step at the first substep from the pose reached then ("achieved" mode), kp 150, critically
    damped; per substep, a position and orientation error towards that goal, decoupled through
    the task-space inertias, plus robosuite's nullspace posture term towards the joints set at
    reset and `qfrc_bias`, clipped to the actuator range; no interpolation, no limits. This class
    computes those torques from the same MuJoCo quantities with the same operations in the same
    order and robosuite's own numba helpers (`opspace_matrices`, `nullspace_torques`,
    `orientation_error`), on arrays of the same memory layout (a Jacobian in the other order changed
    the last bits), so they equal robosuite's bit for bit (tests/test_lean_osc.py). It skips the composite
    controller's bookkeeping, the four Jacobian calls and index copies of `update()`, the
    proprioceptive buffers `robot.control` fills at a policy step, and the recomputed base
    pose: the base is welded to the world (asserted), so its pose is constant and its velocity
    zero. The posture target is read from robosuite's controller at every reset (the IK
    attachment sets it; a hard reset rebuilds the robot).
    """

    def __init__(self, robot, action_slice, sim):
        c = robot.composite_controller.part_controllers["right"]
        default = (c.input_type, c.input_ref_frame, c.impedance_mode, c._goal_update_mode, c.use_ori, c.uncoupling)
        assert default == ("delta", "base", "fixed", "achieved", True, True), default
        assert c.interpolator_pos is c.interpolator_ori is c.position_limits is c.orientation_limits is None
        assert c.lite_physics  # no sim.forward() inside the controller, as in robosuite's lite_physics step
        model = sim.model
        self.site = model.site_name2id(c.ref_name)
        self.base = model.site_name2id(f"{c.naming_prefix}{c.part_name}_center")
        assert model._model.body_weldid[model.site_bodyid[self.base]] == 0, "a moving base needs its pose per substep"
        assert list(c.qpos_index) == list(range(c.qpos_index[0], c.qpos_index[0] + c.joint_dim))
        assert list(c.qvel_index) == list(range(c.qvel_index[0], c.qvel_index[0] + c.joint_dim))
        self.qpos = slice(c.qpos_index[0], c.qpos_index[0] + c.joint_dim)
        self.dofs = slice(c.qvel_index[0], c.qvel_index[0] + c.joint_dim)
        self.action = action_slice
        actuators = list(robot._ref_actuators_indexes_dict["right"])
        assert actuators == list(range(actuators[0], actuators[0] + c.joint_dim))
        self.ctrl = slice(actuators[0], actuators[0] + c.joint_dim)
        self.low, self.high = model.actuator_ctrlrange[self.ctrl].T.copy()  # robot.control's clip
        self.kp_pos, self.kp_ori, self.kd_pos, self.kd_ori = c.kp[:3], c.kp[3:], c.kd[:3], c.kd[3:]
        self.in_low, self.in_high = c.input_min, c.input_max
        self.scale = abs(c.output_max - c.output_min) / abs(c.input_max - c.input_min)  # Controller.scale_action
        self.in_mid, self.out_mid = (c.input_max + c.input_min) / 2.0, (c.output_max + c.output_min) / 2.0
        nv = model._model.nv
        self.jacp, self.jacr, self.full_mass = np.zeros((3, nv)), np.zeros((3, nv)), np.zeros((nv, nv))
        self.jac = np.zeros((6, c.joint_dim))  # robosuite's J_full (C order); its rows are J_pos and J_ori
        self.wrench = np.zeros(6)

    def reset(self, robot):
        self.initial_joint = robot.composite_controller.part_controllers["right"].initial_joint

    def set_goal(self, data, action):
        """The goal pose in the world frame: robosuite's compute_goal_pos/compute_goal_ori, then run_controller's
        base-to-world step (constant within the control step on a fixed base)."""
        u = np.clip(action[self.action], self.in_low, self.in_high)
        delta = (u - self.in_mid) * self.scale + self.out_mid
        origin_pos, origin_ori = np.array(data.site_xpos[self.base]), np.array(data.site_xmat[self.base].reshape(3, 3))
        origin_inv = T.pose_inv(T.make_pose(origin_pos, origin_ori))
        ref = np.eye(4)
        ref[:3, 3] = data.site_xpos[self.site]
        goal_pos = T.pose_in_A_to_pose_in_B(ref, origin_inv)[:3, 3] + delta[0:3]  # world_to_origin_frame
        ref_pose = T.make_pose(data.site_xpos[self.site], data.site_xmat[self.site].reshape(3, 3))
        ref_in_base = T.pose_in_A_to_pose_in_B(ref_pose, origin_inv)  # goal_origin_to_eef_pose
        goal_ori = np.dot(T.quat2mat(T.axisangle2quat(delta[3:6])), ref_in_base[:3, :3])
        self.goal_pos, self.goal_ori = origin_pos + np.dot(origin_ori, goal_pos), np.dot(origin_ori, goal_ori)

    def apply(self, model, data):
        """Writes the arm's torques into `data.ctrl`; call between mj_step1 and mj_step2."""
        mujoco.mj_jacSite(model, data, self.jacp, self.jacr, self.site)
        pos_vel, ori_vel = np.dot(self.jacp, data.qvel), np.dot(self.jacr, data.qvel)  # get_site_xvelp/xvelr
        self.jac[:3], self.jac[3:] = self.jacp[:, self.dofs], self.jacr[:, self.dofs]
        mujoco.mj_fullM(model, self.full_mass, data.qM)
        mass = np.array(self.full_mass[self.dofs, self.dofs], order="F")  # the layout of robosuite's fancy index
        # F = kp e_pos - kd v, Tau = kp e_ori - kd w (the base's velocity is zero; a - b*k is a + (-b)*k bit for bit)
        force = np.multiply(self.goal_pos - data.site_xpos[self.site], self.kp_pos) - np.multiply(pos_vel, self.kd_pos)
        ori_error = orientation_error(self.goal_ori, data.site_xmat[self.site].reshape(3, 3))
        torque = np.multiply(ori_error, self.kp_ori) - np.multiply(ori_vel, self.kd_ori)
        _, lambda_pos, lambda_ori, nullspace = opspace_matrices(mass, self.jac, self.jac[:3], self.jac[3:])
        np.dot(lambda_pos, force, out=self.wrench[:3])  # decoupled: Lambda_pos F, Lambda_ori Tau
        np.dot(lambda_ori, torque, out=self.wrench[3:])
        # Gamma = J^T Lambda F + bias + N^T M (kp (q0 - q) - kv qdot)
        torques = np.dot(self.jac.T, self.wrench) + data.qfrc_bias[self.dofs]
        torques += nullspace_torques(mass, nullspace, self.initial_joint, data.qpos[self.qpos], data.qvel[self.dofs])
        np.minimum(np.maximum(torques, self.low), self.high, out=data.ctrl[self.ctrl])


class RobosuiteTask(gym.Env):
    """One task of TASK_IDS as a gymnasium env (make it with `gymnasium.make(task_id, **options)`).

    Options: `force_range=(lo, hi)` N applies the paper's disturbance to the pot (lift tasks): at
    every control step in `force_window` (inclusive, counted from 0 after reset) each force
    component is drawn uniformly from [lo, hi] with a random sign and held at the pot's centre of
    mass through all physics substeps of that step. `robots` replaces the robot models (same
    count). `lean=False` steps through robosuite's own `env.step` (controllers, observables);
    the default lean step runs the controllers' laws itself (`_LeanJointVelocity`, and
    `_LeanOperationalSpace` for the Sawyer's OSC_POSE; same trajectories, faster: docs/speed.md).
    `hard_reset=True` recompiles the model at every reset, as robosuite does by default
    (0.7-1.4 s); the default soft reset restores the compiled model's initial state and then
    samples the same initial-state distribution. `render_mode="rgb_array"` renders offscreen.
    `substeps` is the number of physics substeps per control step.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": CONTROL_FREQ}

    def __init__(
        self,
        task: str,
        force_range: tuple[float, float] | None = None,
        force_window: tuple[int, int] = FORCE_WINDOW,
        robots: tuple[str, ...] | None = None,
        hard_reset: bool = False,
        lean: bool = True,
        render_mode: str | None = None,
        camera: str | None = None,
        width: int = 256,
        height: int = 256,
    ):
        if task not in _TASKS:
            raise ValueError(f"unknown task {task!r}; valid tasks: {', '.join(TASK_IDS)}")
        cls, default_robots, controllers = _TASKS[task]
        robots = tuple(robots) if robots is not None else default_robots
        if len(robots) != len(default_robots):
            raise ValueError(f"{task} takes {len(default_robots)} robots, got {len(robots)}: {robots}")
        unknown = [r for r in robots if r not in robosuite.ALL_ROBOTS]
        if unknown:
            raise ValueError(f"unknown robot(s) {unknown}; valid robots: {sorted(robosuite.ALL_ROBOTS)}")
        if force_range is not None:
            if cls is PegInHole:
                raise ValueError(f"force_range acts on the pot: lift tasks only, not {task}")
            lo, hi = force_range
            if not 0 <= lo <= hi:
                raise ValueError(f"force_range must satisfy 0 <= lo <= hi (N), got {force_range}")
        if not 0 <= force_window[0] <= force_window[1]:
            raise ValueError(f"force_window must satisfy 0 <= start <= end (steps), got {force_window}")
        if render_mode not in (None, *self.metadata["render_modes"]):
            raise ValueError(f"unknown render_mode {render_mode!r}; valid: None, 'rgb_array'")
        self.task, self.force_range, self.force_window = task, force_range, force_window
        self.render_mode, self.width, self.height = render_mode, width, height
        self.camera = camera or _CAMERAS.get(task, "frontview")
        self.sim_env = cls(
            robots=list(robots),
            controller_configs=[_controller_config(c) for c in controllers],
            use_camera_obs=False,
            has_renderer=False,
            has_offscreen_renderer=render_mode is not None,
            control_freq=CONTROL_FREQ,
            horizon=HORIZON,
            ignore_done=True,
            hard_reset=bool(hard_reset),
        )
        # One random stream for the whole task: robosuite's samplers hold a reference to this generator.
        self._np_random = self.sim_env.rng
        self._pot = getattr(self.sim_env, "pot_body_id", None)
        self._t = 0
        self.lean = lean

        # Agents' layout: [o_1, ..., o_N, o_c] and [u_1, ..., u_N].
        agents, obs_at, act_at = [], 0, 0
        for robot in self.sim_env.robots:
            n_obs, n_act = 2 * len(robot._ref_joint_pos_indexes) + 7, robot.action_dim
            agents.append(Agent(robot.name, slice(obs_at, obs_at + n_obs), slice(act_at, act_at + n_act)))
            obs_at, act_at = obs_at + n_obs, act_at + n_act
        n_shared = len(self.sim_env.shared_observation())
        self.layout = Layout(tuple(agents), slice(obs_at, obs_at + n_shared))
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_at + n_shared,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (act_at,), np.float32)

        # The lean step: robosuite's substep loop (step1, controls, step2) without its bookkeeping.
        jv = [c == "JOINT_VELOCITY" for c in controllers]
        robots_acts = list(zip(self.sim_env.robots, [a.act for a in agents]))
        self._law = _LeanJointVelocity(*zip(*[ra for ra, j in zip(robots_acts, jv) if j])) if any(jv) else None
        self._jv_agents = [i for i, j in enumerate(jv) if j]
        assert all(j or c == "OSC_POSE" for j, c in zip(jv, controllers)), controllers
        self._osc = {i: _LeanOperationalSpace(*robots_acts[i], self.sim_env.sim) for i, j in enumerate(jv) if not j}

    @property
    def substeps(self) -> int:
        """Physics substeps per control step, counted as robosuite's step counts them."""
        return int(self.sim_env.control_timestep / self.sim_env.model_timestep)

    def _observe(self) -> np.ndarray:
        data, parts = self.sim_env.sim.data, []
        for robot in self.sim_env.robots:
            site = robot.eef_site_id["right"]
            parts += [
                data.qpos[robot._ref_joint_pos_indexes],
                data.qvel[robot._ref_joint_vel_indexes],
                data.site_xpos[site],
                T.mat2quat(data.site_xmat[site].reshape(3, 3)),
            ]
        parts.append(self.sim_env.shared_observation())
        return np.concatenate(parts).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:  # reseed in place, keeping the generator robosuite's samplers refer to
            self._np_random.bit_generator.state = np.random.default_rng(seed).bit_generator.state
            self._np_random_seed = seed
        self.sim_env.reset()
        if self._law is not None:
            self._law.reset()
        for i, osc in self._osc.items():
            osc.reset(self.sim_env.robots[i])  # a hard reset rebuilds the robots
        self._t = 0
        self.sim_env.reward()  # fills reward_terms for the initial state
        return self._observe(), dict(self.sim_env.reward_terms)

    def step(self, action):
        if self._pot is not None:  # the disturbance, held by MuJoCo through every substep
            force = np.zeros(3)
            if self.force_range is not None and self.force_window[0] <= self._t <= self.force_window[1]:
                force = self._np_random.uniform(*self.force_range, 3) * self._np_random.choice([-1.0, 1.0], 3)
            self.sim_env.sim.data.xfrc_applied[self._pot, :3] = force
        action = np.asarray(action, dtype=np.float64)
        reward = self._step_lean(action) if self.lean else self.sim_env.step(action)[1]
        self._t += 1
        return self._observe(), float(reward), False, False, dict(self.sim_env.reward_terms)

    def commanded_joint_velocities(self, action) -> list:
        """Per agent, the joint velocities (rad/s) that `action` commands, or None for an agent whose
        controller is not joint velocity (the Sawyer's OSC_POSE); for the coordination plots."""
        commanded = [None] * self.layout.n_agents
        if self._law is not None:
            goal, at = self._law.goal(np.asarray(action, dtype=np.float64)), 0
            for i in self._jv_agents:
                n = self.layout.agents[i].act.stop - self.layout.agents[i].act.start
                commanded[i], at = goal[at : at + n], at + n
        return commanded

    def _step_lean(self, action) -> float:
        env, model, data = self.sim_env, self.sim_env.sim.model._model, self.sim_env.sim.data._data
        if self._law is not None:
            self._law.set_goal(action)
        for substep in range(self.substeps):
            mujoco.mj_step1(model, data)
            if self._law is not None:
                self._law.apply(data)
            for osc in self._osc.values():
                if substep == 0:  # robosuite's policy step: the goal from the pose reached now
                    osc.set_goal(data, action)
                osc.apply(model, data)
            mujoco.mj_step2(model, data)
        env.timestep += 1
        env.cur_time += env.control_timestep
        return env.reward(action)

    def render(self):
        if self.render_mode != "rgb_array":
            raise RuntimeError(f"render() needs render_mode='rgb_array', this env has {self.render_mode!r}")
        return self.sim_env.sim.render(camera_name=self.camera, width=self.width, height=self.height)[::-1]

    def close(self):
        self.sim_env.close()


# ---------------------------------------------------------------------------------------------
# robosuite's own tasks, robots and controllers (robosuite's SAC benchmark), for sac_single.py
# ---------------------------------------------------------------------------------------------
class StockRobosuite(gym.Env):
    """A robosuite environment as robosuite builds it (its robots, controllers, observables and reward),
    as a gymnasium env: `gym.make("robosuite-TwoArmPegInHole-PandaPanda-OSC_POSE")` (STOCK_IDS), or
    `gym.make("robosuite-stock", env_name=..., robots=..., controller=...)` with any of its kwargs.

    The flat observation is robosuite 1.0's, which the benchmark ran: `object-state`, then per robot
    the sine and cosine of its joint positions, its joint velocities, end-effector position and
    quaternion, and the gripper's joint positions and velocities if it has one (robosuite 1.5's
    `proprio-state` adds raw joint positions, joint accelerations and a second quaternion: 46 numbers
    per Panda against 28). The action is robosuite's `action_spec`. `controller` is one of robosuite's
    part controllers for every arm (BASIC composite; JOINT_VELOCITY through robosuite_fix's controller,
    robosuite's crashes). robosuite
    runs with `ignore_done=True` and the `horizon` is gymnasium's time limit: a truncation, never a
    termination. `info` carries `success`. Not robosuite's GymWrapper, whose `reset(seed)` seeds numpy's
    global RNG, which robosuite 1.5 does not draw from: here `reset(seed=k)` reseeds the generator that
    robosuite's initial-joint noise and placement samplers use, so an episode is fixed by its seed. The
    model is built once, from `model_seed` (robosuite draws some object sizes at build time, such as
    TwoArmPegInHole's peg radius); with `hard_reset=True` every reset rebuilds it from the reseeded generator.
    """

    metadata = {"render_modes": []}
    # robosuite 1.0's "robot-state", in its order (robots/single_arm.py of that release)
    ROBOT_KEYS = ("joint_pos_sin", "joint_pos_cos", "joint_vel", "eef_pos", "eef_quat", "gripper_qpos", "gripper_qvel")

    def __init__(
        self,
        env_name: str,
        robots: tuple[str, ...],
        controller: str = "OSC_POSE",
        horizon: int = HORIZON,
        reward_shaping: bool = True,
        hard_reset: bool = False,
        model_seed: int = 0,
        **make_kwargs,
    ):
        from robosuite.controllers import ALL_PART_CONTROLLERS

        if env_name not in robosuite.ALL_ENVIRONMENTS:
            raise ValueError(f"unknown robosuite env_name {env_name!r}; valid: {', '.join(robosuite.ALL_ENVIRONMENTS)}")
        if controller not in ALL_PART_CONTROLLERS:
            raise ValueError(f"unknown controller {controller!r}; valid: {', '.join(ALL_PART_CONTROLLERS)}")
        unknown = [r for r in robots if r not in robosuite.ALL_ROBOTS]
        if unknown:
            raise ValueError(f"unknown robot(s) {unknown}; valid robots: {sorted(robosuite.ALL_ROBOTS)}")
        arm = load_part_controller_config(default_controller=controller)
        if env_name != "TwoArmPegInHole" and make_kwargs.get("gripper_types", "default") is not None:
            arm["gripper"] = {"type": "GRIP"}  # robots with a gripper (all but TwoArmPegInHole's) need its part controller
        self.sim_env = robosuite.make(
            env_name,
            robots=list(robots),
            controller_configs={"type": _COMPOSITE, "body_parts": {"right": arm}},
            has_renderer=False,
            has_offscreen_renderer=False,
            use_camera_obs=False,
            use_object_obs=True,
            reward_shaping=reward_shaping,
            horizon=horizon,
            hard_reset=hard_reset,
            ignore_done=True,
            control_freq=CONTROL_FREQ,
            seed=model_seed,
            **make_kwargs,
        )
        self._np_random = self.sim_env.rng  # robosuite's samplers hold a reference to this generator
        obs_dict = self.sim_env.reset()
        self.keys = ["object-state"] + [
            f"robot{i}_{key}" for i in range(len(robots)) for key in self.ROBOT_KEYS if f"robot{i}_{key}" in obs_dict
        ]
        obs = self._flatten(obs_dict)
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, obs.shape, np.float32)
        low, high = self.sim_env.action_spec
        self.action_space = gym.spaces.Box(low.astype(np.float32), high.astype(np.float32))

    def _flatten(self, obs_dict) -> np.ndarray:
        return np.concatenate([np.ravel(obs_dict[key]) for key in self.keys]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        if seed is not None:  # reseed in place, keeping the generator robosuite's samplers refer to
            self._np_random.bit_generator.state = np.random.default_rng(seed).bit_generator.state
            self._np_random_seed = seed
        return self._flatten(self.sim_env.reset()), {"success": bool(self.sim_env._check_success())}

    def step(self, action):
        obs_dict, reward, _, _ = self.sim_env.step(np.asarray(action, dtype=np.float64))
        return self._flatten(obs_dict), float(reward), False, False, {"success": bool(self.sim_env._check_success())}

    def close(self):
        self.sim_env.close()
