"""The rotation helper against scipy, single values against stacks."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fields import rotation as r

RNG = np.random.default_rng(3)
Q = r.quat_normalize(RNG.normal(size=(50, 4)))
E = np.column_stack([RNG.uniform(-3, 3, 50), RNG.uniform(-1.5, 1.5, 50), RNG.uniform(-3, 3, 50)])


def test_matrix_and_euler_match_scipy():
    assert np.allclose(r.quat_to_matrix(Q), r.to_scipy(Q).as_matrix())
    assert np.allclose(r.euler_to_matrix(*E.T), Rotation.from_euler("ZYX", E[:, ::-1]).as_matrix())
    assert np.allclose(r.quat_to_euler(r.euler_to_quat(*E.T)), E)
    assert np.allclose(r.matrix_to_euler(r.euler_to_matrix(*E.T)), E)
    assert np.allclose(r.matrix_to_quat(r.quat_to_matrix(Q)), Q)
    assert np.allclose(r.from_scipy(r.to_scipy(Q)), Q)


def test_product_rotvec_hat_match_scipy():
    a, b = Q[:25], Q[25:]
    ab = r.to_scipy(a) * r.to_scipy(b)
    assert np.allclose(r.quat_normalize(r.quat_multiply(a, b)), r.from_scipy(ab))
    v = RNG.normal(size=(25, 3))
    assert np.allclose(r.quat_to_matrix(r.axis_angle_to_quat(v)), Rotation.from_rotvec(v).as_matrix())
    assert np.allclose(r.quat_to_rotvec(r.axis_angle_to_quat(0.5 * v)), 0.5 * v)
    assert np.allclose(np.einsum("nij,nj->ni", r.hat(v), v[::-1]), np.cross(v, v[::-1]))
    assert np.allclose(r.vee(r.hat(v)), v)


@pytest.mark.parametrize("i", range(10))
def test_single_value_paths_equal_stacked(i):
    a, b, v = Q[i], Q[-i - 1], RNG.normal(size=3)
    assert np.allclose(r.quat_multiply(a, b), r.quat_multiply(a[None], b[None])[0])
    assert np.allclose(r.quat_to_matrix(a), r.quat_to_matrix(a[None])[0])
    assert np.allclose(r.axis_angle_to_quat(v), r.axis_angle_to_quat(v[None])[0])
    assert np.allclose(r.quat_to_rotvec(a), r.quat_to_rotvec(a[None])[0])
    assert np.allclose(r.quat_to_rotvec(-a), r.quat_to_rotvec(a))  # q and -q: one rotation
    assert np.allclose(r.quat_to_euler_parts(tuple(a)), r.quat_to_euler(a[None])[0], rtol=0, atol=1e-12)
    assert np.allclose(r.hat(v), r.hat(v[None])[0])
    assert np.allclose(r.axis_angle_to_quat(np.zeros(3)), [1, 0, 0, 0])


def test_rows_of_one_quaternion_are_the_matrix_to_the_bit():
    for q in Q:
        rows = r.quat_to_rows(tuple(q.tolist()))
        assert all(type(x) is float for row in rows for x in row)
        assert np.array_equal(np.array(rows), r.quat_to_matrix(q))
