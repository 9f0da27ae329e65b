import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from acciturn_data import so3


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


def test_geodesic_matches_scipy_magnitude(rng):
    A = Rotation.random(500, random_state=1).as_matrix()
    B = Rotation.random(500, random_state=2).as_matrix()
    ref = np.degrees((Rotation.from_matrix(A).inv() * Rotation.from_matrix(B)).magnitude())
    np.testing.assert_allclose(so3.geodesic_deg(A, B), ref, atol=1e-9)


def test_geodesic_is_accurate_near_zero_and_180():
    tiny = so3.rot_z(np.radians(1e-7))
    assert abs(so3.angle_of(tiny) - 1e-7) < 1e-12
    assert abs(so3.angle_of(so3.rot_x(np.pi)) - 180.0) < 1e-9


def test_paper_test_vector():
    pred = so3.euler_to_matrix(45, -10, 15, degrees=True)
    gt = so3.euler_to_matrix(50, 5, -10, degrees=True)
    assert abs(float(so3.geodesic_deg(pred, gt)) - 29.3247) < 5e-5


def test_euler_matches_independent_composition(rng):
    a, e, t = rng.uniform(-np.pi, np.pi, 50), rng.uniform(-np.pi / 2, np.pi / 2, 50), rng.uniform(-np.pi, np.pi, 50)
    for ai, ei, ti, R in zip(a, e, t, so3.euler_to_matrix(a, e, t, degrees=False)):
        ref = np.diag([1, -1, -1]) @ Rotation.from_euler("ZXZ", [ti, ei - np.pi / 2, -ai]).as_matrix()
        np.testing.assert_allclose(R, ref, atol=1e-12)


def test_euler_round_trip_and_ranges(rng):
    R = so3.random_rotations(2000, rng)
    a, e, t = so3.matrix_to_euler(R)
    assert np.all((a >= -np.pi) & (a < np.pi) & (t >= -np.pi) & (t < np.pi))
    assert np.all((e >= -np.pi / 2 - 1e-12) & (e <= np.pi / 2 + 1e-12))
    np.testing.assert_allclose(so3.euler_to_matrix(a, e, t, degrees=False), R, atol=1e-10)
    a0, e0, t0 = rng.uniform(-3, 3, 100), rng.uniform(-1.5, 1.5, 100), rng.uniform(-3, 3, 100)
    a1, e1, t1 = so3.matrix_to_euler(so3.euler_to_matrix(a0, e0, t0, degrees=False))
    np.testing.assert_allclose(np.stack([a1, e1, t1]), np.stack([a0, e0, t0]), atol=1e-9)


@pytest.mark.parametrize("elevation", [90.0, -90.0])
def test_euler_gimbal_poles(elevation):
    R = so3.euler_to_matrix(30.0, elevation, 20.0, degrees=True)
    a, e, t = so3.matrix_to_euler(R, degrees=True)
    assert a == 0.0 and abs(e - elevation) < 1e-9
    np.testing.assert_allclose(so3.euler_to_matrix(a, e, t, degrees=True), R, atol=1e-12)


def test_pascal_camera_looks_at_object_from_azimuth_zero():
    # a = e = θ = 0: the camera sits on the object's -y side looking along +y, and the
    # object's up axis (+z) points up in the image (-y in OpenCV axes).
    R = so3.euler_to_matrix(0, 0, 0, degrees=False)
    np.testing.assert_allclose(R @ np.array([0, 0, 1.0]), [0, -1, 0], atol=1e-12)
    np.testing.assert_allclose(R @ np.array([0, 1.0, 0]), [0, 0, 1], atol=1e-12)


def test_6d_round_trip_and_gram_schmidt(rng):
    R = so3.random_rotations(100, rng)
    np.testing.assert_allclose(so3.matrix_from_6d(so3.matrix_to_6d(R)), R, atol=1e-12)
    x = so3.matrix_to_6d(R) * 3.0 + rng.normal(scale=0.01, size=(100, 6))
    out = so3.matrix_from_6d(x)
    assert np.all(so3.is_rotation(out, atol=1e-10))
    first = x[:, :3] / np.linalg.norm(x[:, :3], axis=1, keepdims=True)
    np.testing.assert_allclose(out[:, :, 0], first, atol=1e-12)


def test_project_to_so3_matches_polar_decomposition(rng):
    from scipy.linalg import polar

    R = so3.random_rotations(20, rng)
    noisy = R + rng.normal(scale=0.05, size=R.shape)
    out = so3.project_to_so3(noisy)
    for M, P in zip(noisy, out):
        U, _ = polar(M)
        np.testing.assert_allclose(P, U, atol=1e-10)
    reflection = np.diag([1.0, 1.0, -1.0])
    assert np.linalg.det(so3.project_to_so3(reflection)) > 0


def test_quat_matches_scipy(rng):
    q = rng.normal(size=(200, 4))
    ref = Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_matrix()
    np.testing.assert_allclose(so3.matrix_from_quat(q), ref, atol=1e-12)
    v = rng.normal(size=(50, 3))
    np.testing.assert_allclose(so3.matrix_from_axis_angle(v), Rotation.from_rotvec(v).as_matrix(), atol=1e-12)


def _brute_force_calibrate(R_ref, R_pred):
    best = None
    for j in range(len(R_ref)):
        delta = R_ref[j].T @ R_pred[j]
        err = np.mean([np.degrees(Rotation.from_matrix((R_ref[i] @ delta).T @ R_pred[i]).magnitude())
                       for i in range(len(R_ref))])
        if best is None or err < best[1]:
            best = (delta, err)
    return best


def test_calibrate_matches_brute_force(rng):
    R_ref = so3.random_rotations(25, rng)
    delta_true = so3.random_rotations(1, rng)[0]
    noise = so3.matrix_from_axis_angle(rng.normal(scale=0.1, size=(25, 3)))
    R_pred = R_ref @ delta_true @ noise
    delta, err = so3.calibrate(R_ref, R_pred)
    ref_delta, ref_err = _brute_force_calibrate(R_ref, R_pred)
    np.testing.assert_allclose(delta, ref_delta, atol=1e-12)
    assert abs(err - ref_err) < 1e-6


def test_calibrate_noise_free_recovers_right_multiplied_delta(rng):
    R_true = so3.random_rotations(40, rng)
    S = so3.random_rotations(1, rng)[0]
    R_sfm = R_true @ S  # the SfM ambiguity sits on the right
    delta, err = so3.calibrate(R_sfm, R_true)
    assert err < 1e-6
    assert so3.geodesic_deg(delta, S.T) < 1e-6
    # a left-multiplied model would not fit these poses
    left = R_true[0] @ R_sfm[0].T
    assert np.mean(so3.geodesic_deg(left @ R_sfm, R_true)) > 10


def test_calibrate_refinement_lowers_error(rng):
    R_ref = so3.random_rotations(200, rng)
    delta_true = so3.random_rotations(1, rng)[0]
    R_pred = R_ref @ delta_true @ so3.matrix_from_axis_angle(rng.normal(scale=0.08, size=(200, 3)))
    d0, e0 = so3.calibrate(R_ref, R_pred)
    d1, e1 = so3.calibrate(R_ref, R_pred, refine=True)
    assert e1 <= e0
    assert so3.geodesic_deg(d1, delta_true) <= so3.geodesic_deg(d0, delta_true) + 0.5


def test_calibrate_rejects_bad_shapes():
    with pytest.raises(ValueError):
        so3.calibrate(np.zeros((3, 3, 3)), np.zeros((4, 3, 3)))


def test_pairwise_relative_errors_are_frame_free(rng):
    R = so3.random_rotations(10, rng)
    S = so3.random_rotations(1, rng)[0]
    errs = so3.pairwise_relative_errors_deg(R @ S, R)
    assert errs.shape == (45,) and errs.max() < 1e-6


def test_axis_rotations_are_right_handed():
    c, s = np.cos(0.3), np.sin(0.3)
    assert np.allclose(so3.rot_x(0.3), [[1, 0, 0], [0, c, -s], [0, s, c]])
    assert np.allclose(so3.rot_y(0.3), [[c, 0, s], [0, 1, 0], [-s, 0, c]])
    assert np.allclose(so3.rot_z(0.3), [[c, -s, 0], [s, c, 0], [0, 0, 1]])
    assert so3.rot_z(np.zeros((2, 5))).shape == (2, 5, 3, 3)


def test_axis_angle_from_matrix_inverts_rodrigues_near_zero_and_pi():
    rng = np.random.default_rng(5)
    axes = rng.normal(size=(200, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, np.pi, 194), [0.0, 1e-8, np.pi - 1e-6, np.pi - 1e-4, np.pi, 2e-3]])
    rv = axes * angles[:, None]
    back = so3.axis_angle_from_matrix(so3.matrix_from_axis_angle(rv))
    np.testing.assert_allclose(so3.matrix_from_axis_angle(back), so3.matrix_from_axis_angle(rv), atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(back, axis=1), angles, atol=1e-9)
    below_pi = angles < np.pi - 1e-3
    np.testing.assert_allclose(back[below_pi], rv[below_pi], atol=1e-9)


def test_turn_axis_is_the_up_axis_in_the_sfm_frame_pointing_up_in_the_images():
    """A turntable R_i = Euler(a_i, e, 0) @ S turns about S^T z (object up), whose camera image
    points up (negative OpenCV y), whatever the arbitrary frame S and the turn direction."""
    rng = np.random.default_rng(2)
    for k in range(5):
        S = so3.random_rotations(1, rng)[0]
        az = np.linspace(0, 250, 30) * (1 if k % 2 else -1)
        R = so3.euler_to_matrix(az, np.full(30, 5.0 + 6 * k), np.zeros(30), degrees=True) @ S
        axis = so3.turn_axis(R)
        np.testing.assert_allclose(axis, S.T @ np.array([0.0, 0.0, 1.0]), atol=1e-9)
        assert np.all((R @ axis)[:, 1] < 0)
    np.testing.assert_array_equal(so3.turn_axis(np.repeat(np.eye(3)[None], 4, 0)), [0.0, 0.0, 1.0])
