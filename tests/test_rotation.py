"""The rotation helper against scipy, single values against stacks."""
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fields import rotation as r
from ulps import assert_ulps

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
    # Two paths, floats and arrays, the same expressions in the same order: apart only
    # where one side fused an a*b+c (a compiler may; CPython and numpy's loops do not),
    # 1 ulp of the products' magnitude each. A product's component: 3 such sums of terms
    # whose magnitudes add up to at most |a||b| = 1, so 3 ulps of 1; the matrix: 1 in
    # y*y + z*z (<= 1), doubled, and 1 - 2s rounded after it: 3 ulps of 1.
    assert_ulps(r.quat_multiply(a, b), r.quat_multiply(a[None], b[None])[0], 3, scale=1.0)
    assert_ulps(r.quat_to_matrix(a), r.quat_to_matrix(a[None])[0], 3, scale=1.0)
    # hat: negations and copies, which round nothing; 1 ulp is only the nudge's margin.
    assert_ulps(r.hat(v), r.hat(v[None])[0], 1)
    # q and -q, the same code twice: (-w)/(-n) is w/n exactly, and from there the same
    # operations on the same floats, so to the bit.
    assert np.array_equal(r.quat_to_rotvec(-a), r.quat_to_rotvec(a))
    # libm's sin, cos, atan2 and asin against numpy's (here its AVX-512 kernels), each
    # within 1 ulp of the correctly rounded value, so 2 apart: the Euler angles of the
    # same arguments; cos(a/2), and x sin(a/2) / a or x 2 atan2(s, w) / s with the
    # division's and the product's roundings on each side, 4.
    assert_ulps(r.quat_to_euler_parts(tuple(a)), r.quat_to_euler(a[None])[0], 2)
    assert_ulps(r.axis_angle_to_quat(v), r.axis_angle_to_quat(v[None])[0], 4)
    assert_ulps(r.quat_to_rotvec(a), r.quat_to_rotvec(a[None])[0], 4)
    assert np.allclose(r.axis_angle_to_quat(np.zeros(3)), [1, 0, 0, 0])


def test_rows_of_one_quaternion_are_the_matrix():
    for q in Q:
        rows = r.quat_to_rows(tuple(q.tolist()))
        assert all(type(x) is float for row in rows for x in row)
        # Two codes of the same expressions in the same order: apart only by a fused
        # a*b+c, as above: 3 ulps of 1 (1 in the sum of squares, doubled, 1 in 1 - 2s).
        assert_ulps(np.array(rows), r.quat_to_matrix(q), 3, scale=1.0)
    # The bound tells a real difference: the matrix of a quaternion 2e-15 off in w.
    q = Q[0] + [2e-15, 0.0, 0.0, 0.0]
    with pytest.raises(AssertionError):
        assert_ulps(np.array(r.quat_to_rows(tuple(Q[0].tolist()))), r.quat_to_matrix(q), 3,
                    scale=1.0)
