"""robosuite 1.5.2 workaround: a JointVelocityController that can be built (paper §Environments: every arm
but the asymmetric task's Sawyer is joint velocity).

robosuite 1.5.2's `JointVelocityController.__init__` assigns `self.torque_compensation`, which the base
Controller defines as a read-only property (the gravity-compensation torques), so construction raises
AttributeError; `run_controller` then tests that array as a flag. `_JointVelocityController` stores the flag
under the name the upstream fix uses (`use_torque_compensation`) and repeats `run_controller` with the flag
read from there. It is built through a registered composite controller (`CLAS_BASIC`, registered on import),
so no robosuite file or global factory is patched.

Delete this module as one unit when robosuite ships ARISE-Initiative/robosuite PR #794/#795
(tests/test_envs.py's canary `test_upstream_joint_velocity_controller_is_still_broken` fails then): import
nothing from it and set robosuite_tasks.py's `_COMPOSITE` to robosuite's own "BASIC" composite controller.
The lean step (robosuite_tasks.py's `_LeanJointVelocity`) reads the flag by the upstream name and stays.
"""

import numpy as np
from robosuite.controllers.composite.composite_controller import CompositeController, register_composite_controller
from robosuite.controllers.parts.controller_factory import controller_factory
from robosuite.controllers.parts.generic.joint_vel import JointVelocityController


class _JointVelocityController(JointVelocityController):
    @property
    def torque_compensation(self):
        return self.sim.data.qfrc_bias[self.qvel_index]  # gravity + Coriolis, as the base class

    @torque_compensation.setter
    def torque_compensation(self, flag):  # upstream's __init__ assigns the flag here
        self.use_torque_compensation = bool(flag)

    def run_controller(self):
        if self.goal_vel is None:
            self.set_goal(np.zeros(self.joint_dim))
        self.update()
        if self.interpolator is not None and self.interpolator.order == 1:
            self.current_vel = self.interpolator.get_interpolated_goal()
        else:
            self.current_vel = np.array(self.goal_vel)
        # PID on the velocity error, as upstream
        err = self.current_vel - self.joint_vel
        derr = err - self.last_err
        self.last_err = err
        self.derr_buf.push(derr)
        if not self.saturated:  # anti-windup
            self.summed_err += err
        torques = self.kp * err + self.ki * self.summed_err + self.kd * self.derr_buf.average
        if self.use_torque_compensation:
            torques = torques + self.torque_compensation
        self.torques = self.clip_torques(torques)
        self.saturated = not np.array_equal(self.torques, torques)
        self.new_update = True  # what the base class's run_controller does
        return self.torques


@register_composite_controller
class FixedJointVelocityComposite(CompositeController):
    """robosuite's BASIC composite controller, building `_JointVelocityController` for JV arms."""

    name = "CLAS_BASIC"

    def _init_controllers(self):
        for part, params in self.part_controller_config.items():
            if params["type"] == "JOINT_VELOCITY" and part in self.arms:
                self.part_controllers[part] = _JointVelocityController(interpolator=None, **params)
            else:
                self.part_controllers[part] = controller_factory(part, params["type"], params)
