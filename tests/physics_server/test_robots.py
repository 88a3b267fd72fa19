"""Robot models: the generated URDF loaded by Pinocchio and by MuJoCo is one model."""

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from coop.core.errors import RobotModelError
from coop.core.robots import get_robot_type, robot_type_names
from coop.core.types import BasePose
from coop.model.robot import build_model, tool_frame_id
from physics_server.robot import robot_spec

TYPES = robot_type_names()


def test_registry_has_the_paper_robot_and_a_panda():
    assert {"ur5_base", "panda_base"} <= set(TYPES)
    assert get_robot_type("ur5_base").nv == 8
    assert get_robot_type("panda_base").nv == 9


def test_unknown_type_lists_the_valid_ones():
    with pytest.raises(RobotModelError, match="unknown robot type 'kuka'.*ur5_base.*panda_base"):
        get_robot_type("kuka")


@pytest.mark.parametrize("name", TYPES)
def test_urdf_has_only_meshes_mujoco_reads(name):
    urdf = get_robot_type(name).urdf()
    assert ".dae" not in urdf and "package://" not in urdf


@pytest.mark.parametrize("name", TYPES)
def test_pinocchio_and_mujoco_agree(name):
    """M(q) (with armature), bias forces C(q, v) v + g(q), viscous friction and the tool
    Jacobian agree to 1e-9 at random states."""
    rt = get_robot_type(name)
    model = build_model(name)
    data = model.createData()
    mjm = robot_spec(name).compile()
    mjd = mujoco.MjData(mjm)
    np.testing.assert_array_equal(mjm.dof_armature, rt.armature)
    np.testing.assert_array_equal(model.armature, rt.armature)
    np.testing.assert_array_equal(mjm.dof_damping, rt.damping)
    tool = mjm.body("tool").id
    rng = np.random.default_rng(7)
    for _ in range(20):
        q = rng.uniform(-2.0, 2.0, model.nq)
        v = rng.uniform(-1.5, 1.5, model.nv)
        mjd.qpos[:] = q
        mjd.qvel[:] = v
        mujoco.mj_forward(mjm, mjd)
        M_mj = np.zeros((mjm.nv, mjm.nv))
        mujoco.mj_fullM(mjm, mjd, M_mj)
        M_pin = pin.crba(model, data, q)
        M_pin = np.triu(M_pin) + np.triu(M_pin, 1).T
        np.testing.assert_allclose(M_pin, M_mj, atol=1e-9, rtol=0)
        np.testing.assert_allclose(
            pin.rnea(model, data, q, v, np.zeros(model.nv)), mjd.qfrc_bias, atol=1e-9, rtol=0
        )
        np.testing.assert_allclose(mjd.qfrc_passive, -rt.damping * v, atol=1e-9, rtol=0)
        J = pin.computeFrameJacobian(model, data, q, tool_frame_id(model), pin.LOCAL_WORLD_ALIGNED)
        jacp = np.zeros((3, mjm.nv))
        jacr = np.zeros((3, mjm.nv))
        mujoco.mj_jacBody(mjm, mjd, jacp, jacr, tool)
        np.testing.assert_allclose(J, np.vstack([jacp, jacr]), atol=1e-9, rtol=0)
        np.testing.assert_allclose(
            data.oMf[tool_frame_id(model)].translation, mjd.xpos[tool], atol=1e-9, rtol=0
        )


def test_armature_makes_the_papers_velocity_gain_stable():
    """k_q dt / M_jj < 2 on every joint at the paper's k_q = 80 and dt = 1 ms (docs/NOTES.md); the
    bare example-robot-data wrist would give 4.7."""
    k_q, dt = 80.0, 1e-3
    for name in TYPES:
        model = build_model(name)
        data = model.createData()
        rng = np.random.default_rng(1)
        for _ in range(20):
            q = rng.uniform(-2.0, 2.0, model.nq)
            M = pin.crba(model, data, q)
            assert np.max(k_q * dt / np.diag(M)) < 2.0


def test_base_placement_moves_the_robot():
    model = build_model("ur5_base", BasePose(x=1.0, y=-2.0, z=0.5, yaw=np.pi / 2))
    ref = build_model("ur5_base")
    q = np.zeros(model.nq)
    d, dr = model.createData(), ref.createData()
    pin.framesForwardKinematics(model, d, q)
    pin.framesForwardKinematics(ref, dr, q)
    p_ref = dr.oMf[tool_frame_id(ref)].translation
    R = pin.utils.rotate("z", np.pi / 2)
    np.testing.assert_allclose(
        d.oMf[tool_frame_id(model)].translation, R @ p_ref + [1.0, -2.0, 0.5], atol=1e-12
    )
