"""Session simulator: rig, motion programme, detection model, timing, images, session files."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from mvcap.formats.rig_io import load_rig
from mvcap.geometry.camera import Camera, Rig
from mvcap.hand.model import (
    FINGER_KEYPOINTS,
    JOINT_NAMES,
    HandModel,
    forward_kinematics,
    within_limits,
)
from mvcap.sim.config import SimulationConfig, SimulationError
from mvcap.sim.detections import EPOCH_NS, capture_keypoints, nominal_times_ns, palm_occlusion, simulate_detections
from mvcap.sim.motion import HARD_STRETCH_FRAMES, motion_continuity, motion_phases, simulate_motion
from mvcap.sim.render import encode_jpeg, render_image
from mvcap.sim.rig import WORKSPACE_CENTER, make_rig
from mvcap.sim.simulate import simulate_session

REPO = Path(__file__).resolve().parents[1]
HAND = HandModel.default()
RIG = make_rig(4, seed=0)
HAS_SESSION = importlib.util.find_spec("mvcap.formats.session") is not None
needs_session = pytest.mark.skipif(
    not HAS_SESSION, reason="mvcap.formats.session (the file format) is not in the tree yet"
)

FLEX = np.array([JOINT_NAMES.index(f"{finger}_{joint}") for finger in ("index", "middle", "ring", "pinky")
                 for joint in ("mcp_flex", "pip_flex")]).reshape(4, 2)  # fmt: skip
ABDUCTION = np.array([JOINT_NAMES.index(name) for name in ("thumb_cmc_abd", "index_mcp_abd", "middle_mcp_abd",
                                                          "ring_mcp_abd", "pinky_mcp_abd")])  # fmt: skip


def motion_keypoints(n_frames=300, fps=30.0, kind="mixed", seed=0, hand=HAND):
    joints, rotations, translations = simulate_motion(
        n_frames, fps, kind, np.random.default_rng(seed), hand=hand
    )
    return joints, rotations, translations, forward_kinematics(hand, joints, rotations, translations)


# --------------------------------------------------------------------------------------------------
# Rig


def test_rig_geometry_is_plausible_and_seeded():
    assert RIG.names == ["cam0", "cam1", "cam2", "cam3"]
    assert make_rig(4, seed=0) == RIG and make_rig(4, seed=1) != RIG
    directions = RIG.centers - WORKSPACE_CENTER
    distances = np.linalg.norm(directions, axis=1)
    assert np.all((distances > 0.6) & (distances < 1.0))
    unit = directions / distances[:, None]
    neighbour_angles = np.rad2deg(np.arccos(np.sum(unit[1:] * unit[:-1], axis=1)))
    assert np.all((neighbour_angles > 55) & (neighbour_angles < 90)), neighbour_angles
    assert np.all(RIG.centers[:, 2] > WORKSPACE_CENTER[2])  # all above the hand, at different heights
    assert np.ptp(RIG.centers[:, 2]) > 0.1
    for camera in RIG.cameras:
        fx, fy, cx, cy = camera.K[0, 0], camera.K[1, 1], camera.K[0, 2], camera.K[1, 2]
        assert 60 <= np.rad2deg(2 * np.arctan(camera.width / 2 / fx)) <= 80
        assert abs(fy / fx - 1) < 0.003
        assert (
            abs(cx - camera.width / 2) < 0.02 * camera.width
            and abs(cy - camera.height / 2) < 0.02 * camera.height
        )
        k1, k2, p1, p2, _ = camera.dist
        assert -0.3 <= k1 <= -0.1 and 0 <= k2 <= 0.1 and max(abs(p1), abs(p2)) < 0.002
        # Aimed at the workspace: its centre images near the principal point (aim within 2 cm at ~0.8 m).
        assert np.linalg.norm(camera.project(WORKSPACE_CENTER) - [cx, cy]) < 50


def test_sample_rig_file_is_make_rig_seed_0():
    """The committed rig was made on another machine: equal within far less than any physical meaning.

    make_rig's numbers go through trigonometry and BLAS, whose last bits differ between CPUs (~1e-16 relative);
    1e-9 (a nanometre, a nanopixel, a nanoradian of R's entries) is seven orders above that and far below any
    calibration's precision.
    """
    committed = load_rig(REPO / "calib" / "sample_rig_truth.yaml")
    assert committed.names == RIG.names
    for saved, made in zip(committed.cameras, RIG.cameras, strict=True):
        assert saved.image_size == made.image_size and saved.rms_px == made.rms_px
        for name in ("K", "dist", "R", "t"):
            np.testing.assert_allclose(getattr(saved, name), getattr(made, name), rtol=0, atol=1e-9, err_msg=name)


def test_make_rig_rejects_a_single_camera():
    with pytest.raises(SimulationError, match="n_cameras"):
        make_rig(1)


# --------------------------------------------------------------------------------------------------
# Motion


@pytest.mark.parametrize("kind", ["mixed", "smooth", "hard"])
def test_motion_respects_limits_and_dip_coupling(kind):
    joints, rotations, translations, _ = motion_keypoints(kind=kind, seed=3)
    assert joints.shape == (300, 20) and rotations.shape == (300, 3, 3) and translations.shape == (300, 3)
    assert within_limits(joints, atol=0.0).all()
    pip = [JOINT_NAMES.index(f"{f}_pip_flex") for f in ("index", "middle", "ring", "pinky")]
    dip = [JOINT_NAMES.index(f"{f}_dip_flex") for f in ("index", "middle", "ring", "pinky")]
    np.testing.assert_allclose(joints[:, dip], 2.0 / 3.0 * joints[:, pip], rtol=0, atol=1e-15)
    identity = np.broadcast_to(np.eye(3), (300, 3, 3))
    np.testing.assert_allclose(rotations @ rotations.transpose(0, 2, 1), identity, atol=1e-12)


def test_palm_moves_and_turns_over_the_workspace():
    _, rotations, translations, _ = motion_keypoints(n_frames=600, seed=0)
    centroid = rotations @ HAND.rest_keypoints().mean(axis=0) + translations  # of the open hand
    assert np.all(np.abs(centroid - WORKSPACE_CENTER) < [0.081, 0.061, 0.061])
    assert np.ptp(centroid, axis=0).min() > 0.03  # it does move along every axis
    turned = np.rad2deg(
        np.arccos(np.clip((np.trace(rotations[0].T @ rotations, axis1=1, axis2=2) - 1) / 2, -1, 1))
    )
    assert turned.max() > 60  # turns by well over 60 deg away from its starting orientation
    speed = np.linalg.norm(np.diff(centroid, axis=0), axis=1) * 30.0
    assert speed.max() < 0.5  # m/s: smooth hand motion, no jumps of the palm


def test_mixed_programme_has_grasp_pinches_and_hard_case():
    joints, _, _, keypoints = motion_keypoints()
    phases = {name: (start, stop) for name, start, stop in motion_phases(300, 30.0, "mixed")}
    assert set(phases) == {"natural", "grasp", "pinch_index", "zero", "hard", "release", "pinch_middle"}

    def hold(name):  # the middle third of a ramp-hold-ramp phase
        start, stop = phases[name]
        third = (stop - start) // 3
        return slice(start + third, start + 2 * third)

    for name, tip in (("pinch_index", 8), ("pinch_middle", 12)):
        gap = np.linalg.norm(keypoints[hold(name), 4] - keypoints[hold(name), tip], axis=-1)
        assert gap.max() < 0.010, (name, gap.max())
    assert np.all(np.rad2deg(joints[hold("grasp")][:, FLEX]) > 75)  # all fingers flexed together
    # Outside the pinches, the thumb and index tips are well apart.
    assert np.linalg.norm(keypoints[:40, 4] - keypoints[:40, 8], axis=-1).min() > 0.02


def hard_changes(joints, first):
    """Per-frame flexion changes (deg) of index..pinky MCP/PIP after ``first``: (n, 4, 2)."""
    return np.rad2deg(np.abs(np.diff(joints[first:], axis=0)))[:, FLEX]


@pytest.mark.parametrize("kind", ["mixed", "hard"])
def test_hard_case_starts_from_zero_with_large_interframe_flexion(kind):
    joints, *_ = motion_keypoints(kind=kind, seed=7)
    start, stop = next(
        (start, stop) for name, start, stop in motion_phases(300, 30.0, kind) if name == "hard"
    )
    zero = start - 1
    assert np.all(joints[zero] == 0.0)
    n_jumps = HARD_STRETCH_FRAMES if kind == "mixed" else 299
    assert stop - start == n_jumps
    changes = hard_changes(joints[:stop], zero)  # (n_jumps, 4 fingers, 2 joints)
    assert changes.shape[0] == n_jumps
    moved = (changes >= 40.0 - 1e-9) & (changes <= 70.0 + 1e-9)
    # Every frame of the stretch moves at least two of index..pinky by 40-70 deg at MCP and PIP (three
    # to five fingers move in all), and nothing steps by more than 70 deg.
    assert np.all(moved.all(axis=2).sum(axis=1) >= 2)
    assert changes.max() <= 70.0 + 1e-9
    abduction_changes = np.rad2deg(np.abs(np.diff(joints[zero:stop][:, ABDUCTION], axis=0)))
    assert np.all(abduction_changes.max(axis=1) > 1.0) and abduction_changes.max() > 10.0


def test_smooth_motion_has_no_hard_case():
    joints, *_ = motion_keypoints(kind="smooth", seed=1)
    assert np.rad2deg(np.abs(np.diff(joints, axis=0))).max() < 10.0  # deg per frame at 30 fps
    assert motion_phases(300, 30.0, "smooth") == [("natural", 0, 300)]


def test_shorter_motion_is_a_prefix_of_a_longer_one():
    short = simulate_motion(120, 30.0, "mixed", np.random.default_rng(5))
    long = simulate_motion(300, 30.0, "mixed", np.random.default_rng(5))
    for a, b in zip(short, long, strict=True):
        np.testing.assert_array_equal(a, b[:120])


@pytest.mark.parametrize(("kind", "seed", "side", "scale"),
                         [("mixed", 0, "right", 1.0), ("mixed", 1, "left", 1.0), ("hard", 2, "right", 1.2),
                          ("smooth", 3, "left", 1.2), ("hard", 4, "right", 0.5)])  # fmt: skip
def test_every_camera_sees_the_whole_hand_throughout(kind, seed, side, scale):
    hand = HandModel.default(side, scale)
    *_, keypoints = motion_keypoints(n_frames=360, kind=kind, seed=seed, hand=hand)
    for camera in RIG.cameras:
        depth = camera.world_to_camera(keypoints)[..., 2]
        assert depth.min() > 0.3
        pixels = camera.project(keypoints)
        margin = np.minimum(pixels, np.array(camera.image_size) - 1 - pixels).min()
        assert margin > 10, (camera.name, margin)


# --------------------------------------------------------------------------------------------------
# Detections


def detections(config, seed=11, kind="mixed", rig=RIG):
    *_, keypoints = motion_keypoints(n_frames=config.n_frames, fps=config.fps, kind=kind, seed=seed)
    return keypoints, simulate_detections(rig, keypoints, config, np.random.default_rng(seed))


def test_detection_noise_outliers_dropout_and_scores():
    config = SimulationConfig(n_frames=150, noise_px=1.5, outlier_fraction=0.1, dropout=0.05)
    _, result = detections(config)
    detected, outlier = result.detected, result.outlier
    assert result.points.shape == (4, 150, 21, 2) and result.scores.shape == (4, 150, 21)
    # Inlier noise: zero-mean, sigma = noise_px on each axis (10 % is ~20 standard errors here).
    residual = (result.points - result.true_points)[detected & ~outlier]
    assert residual.shape[0] > 10_000
    np.testing.assert_allclose(residual.std(axis=0), config.noise_px, rtol=0.10)
    np.testing.assert_allclose(residual.mean(axis=0), 0.0, atol=0.1)
    # Outliers: a binomial fraction of the detected keypoints (4 standard deviations).
    n = detected.sum()
    p = config.outlier_fraction
    assert abs(outlier.sum() / n - p) < 4 * np.sqrt(p * (1 - p) / n)
    assert not np.any(outlier & ~detected)
    distance = np.linalg.norm((result.points - result.true_points)[outlier], axis=-1)
    assert np.mean(distance > 5 * config.noise_px + 4 * config.noise_px) > 0.95  # gross, not noise
    # One kind of outlier takes the same keypoint of a neighbouring finger.
    fingers = FINGER_KEYPOINTS[:, :].ravel()
    index = np.nonzero(outlier)
    on_neighbour = np.zeros(index[0].size, dtype=bool)
    for shift in (-4, 4):
        neighbour = index[2] + shift
        valid = np.isin(index[2], fingers) & np.isin(neighbour, fingers)
        target = result.true_points[index[0], index[1], np.clip(neighbour, 0, 20)]
        close = np.linalg.norm(result.points[index] - target, axis=-1) < 5 * config.noise_px
        on_neighbour |= valid & close
    assert 0.15 < on_neighbour.mean() < 0.5  # one kind in three (thumb/pinky/wrist slots differ)
    # Dropout: random missing keypoints among the visible ones, binomial.
    visible = (
        np.all((result.true_points >= 0) & (result.true_points <= [1279, 719]), axis=-1) & ~result.occluded
    )
    dropped = (visible & ~detected).sum() / visible.sum()
    assert abs(dropped - config.dropout) < 4 * np.sqrt(config.dropout * (1 - config.dropout) / visible.sum())
    # Scores: in (0, 1], NaN when missing; lower for outliers on average, yet not a perfect tell.
    scores = result.scores
    assert np.all(np.isnan(scores[~detected])) and np.all((scores[detected] > 0) & (scores[detected] <= 1))
    assert scores[outlier].mean() < scores[detected & ~outlier].mean() - 0.1
    assert np.mean(scores[outlier] > np.median(scores[detected & ~outlier])) > 0.05


def test_timestamps_have_offsets_and_jitter_below_a_quarter_period():
    config = SimulationConfig(n_frames=300, jitter_ms=2.0, fps=30.0)
    _, result = detections(config)
    nominal = nominal_times_ns(300, 30.0)
    assert nominal[0] == EPOCH_NS + round(0.5e9 / 30)
    error_ms = (result.times_ns - nominal) / 1e6
    assert result.times_ns.dtype == np.int64
    assert np.abs(error_ms).max() < 250 / 30.0
    assert np.all(np.diff(result.times_ns, axis=1) > 0)
    # A fixed offset per camera (within +-jitter_ms) plus jitter of sigma jitter_ms (~4 % standard error).
    offsets = error_ms.mean(axis=1)
    assert np.all(np.abs(offsets) < 2.0 + 4 * 2.0 / np.sqrt(300)) and np.ptp(offsets) > 0.5
    np.testing.assert_allclose((error_ms - offsets[:, None]).std(axis=1), 2.0, rtol=0.15)


def test_zero_jitter_gives_synchronised_exact_projections():
    config = SimulationConfig(n_frames=30, jitter_ms=0.0, noise_px=0.0, outlier_fraction=0.0, dropout=0.0)
    keypoints, result = detections(config)
    assert np.all(result.times_ns == nominal_times_ns(30, 30.0)[None])
    np.testing.assert_array_equal(result.true_points, RIG.project(keypoints))
    visible = result.detected
    np.testing.assert_array_equal(result.points[visible], result.true_points[visible])
    assert visible.mean() > 0.95


def test_capture_keypoints_interpolate_to_each_cameras_time():
    keypoints = np.cumsum(np.ones((5, 21, 3)), axis=0) * 0.01  # moves 1 cm per frame on every axis
    times = nominal_times_ns(5, 30.0)[None] + np.array([[3_000_000], [-4_000_000]])
    moved = capture_keypoints(keypoints, times, 30.0)
    expected_shift = np.array([0.003, -0.004]) * 30.0 * 0.01
    np.testing.assert_allclose(moved[:, 1:4] - keypoints[None, 1:4], np.broadcast_to(
        expected_shift[:, None, None, None], (2, 3, 21, 3)), atol=1e-12)  # fmt: skip


def test_capture_holds_the_pose_across_the_hard_case_jumps():
    continuous = motion_continuity(300, 30.0, "mixed")
    start, stop = next((a, b) for name, a, b in motion_phases(300, 30.0, "mixed") if name == "hard")
    assert not continuous[start - 1 : stop - 1].any() and continuous[: start - 1].all()
    assert continuous[stop - 1 :].all() and not motion_continuity(50, 30.0, "hard").any()
    config = SimulationConfig(n_frames=300, noise_px=0.0, outlier_fraction=0.0)
    keypoints, result = detections(config, seed=2)
    held = simulate_detections(RIG, keypoints, config, np.random.default_rng(2), continuous=continuous)
    exact = RIG.project(keypoints)
    hard = slice(start, stop - 1)  # frames whose both neighbouring steps are jumps
    np.testing.assert_allclose(held.true_points[:, hard], exact[:, hard], atol=1e-9)
    assert np.abs(result.true_points[:, hard] - exact[:, hard]).max() > 5.0  # interpolating would smear
    smooth = slice(0, start - 2)
    np.testing.assert_array_equal(held.true_points[:, smooth], result.true_points[:, smooth])


def looking(center, forward_down):
    """A camera at ``center`` looking along -z (``forward_down``) or +z of the world."""
    rotation = np.diag([1.0, -1.0, -1.0]) if forward_down else np.eye(3)
    return Camera(name="down" if forward_down else "up", image_size=(1280, 720),
                  K=[[900.0, 0, 640], [0, 900.0, 360], [0, 0, 1]], dist=np.zeros(5), R=rotation,
                  t=-rotation @ np.asarray(center))  # fmt: skip


def test_fingertip_behind_the_palm_is_occluded_only_from_that_side():
    keypoints = HAND.rest_keypoints().copy()  # palm frame = world: palm in z = 0, back of the hand +z
    palm_centre = keypoints[[0, 5, 9, 13, 17]].mean(axis=0)
    keypoints[8] = palm_centre - [0.0, 0.0, 0.03]  # index tip 3 cm under the palm
    above, below = np.r_[palm_centre[:2], 0.7], np.r_[palm_centre[:2], -0.7]
    occluded, clearance = palm_occlusion(np.stack([above, below]), keypoints[None])
    expected = np.zeros((2, 1, 21), dtype=bool)
    expected[0, 0, 8] = True
    np.testing.assert_array_equal(occluded, expected)
    assert clearance[0, 0, 8] == 0.0 and np.isinf(clearance[1, 0, 8])
    # The thumb tip lies off the palm's edge in the view from above: visible, with its clearance in metres.
    assert 0.02 < clearance[0, 0, 4] < 0.2
    # Through the detection model: hidden from the camera above, detected from below, unless disabled.
    rig = Rig([looking(above, True), looking(below, False)])
    frames = np.broadcast_to(keypoints, (3, 21, 3))
    quiet = dict(n_frames=3, noise_px=0.0, outlier_fraction=0.0, dropout=0.0, jitter_ms=0.0)
    result = simulate_detections(rig, frames, SimulationConfig(**quiet), np.random.default_rng(0))
    assert np.all(result.occluded[0, :, 8]) and not np.any(result.detected[0, :, 8])
    assert np.all(result.detected[1]) and np.all(result.detected[0, :, np.r_[0:8, 9:21]])
    assert result.scores[0, 0, 4] < 1.0  # grazing the palm's edge lowers the score
    seen = simulate_detections(
        rig, frames, SimulationConfig(**quiet, occlusion=False), np.random.default_rng(0)
    )
    assert np.all(seen.detected) and np.all(seen.occluded[0, :, 8])


def test_flexed_fingers_hide_behind_the_palm_from_the_back():
    fist = HAND.expand(np.deg2rad([30.0, 10.0, 45.0, 50.0] + [80.0, 0.0, 95.0] * 4))
    keypoints = forward_kinematics(HAND, fist)
    occluded, _ = palm_occlusion(np.array([[0.05, 0.0, 0.6], [0.05, 0.0, -0.6]]), keypoints[None])
    assert occluded[0, 0, [7, 8, 11, 12, 15, 16]].all()  # index..ring DIP and tip from the back
    assert not occluded[1].any()  # from the palm side the curled fingers are in front


# --------------------------------------------------------------------------------------------------
# Images


def test_rendered_image_shows_the_hand_where_it_projects():
    *_, keypoints = motion_keypoints(n_frames=60)
    camera = RIG["cam1"]
    image = render_image(camera, keypoints[50])
    assert image.shape == (720, 1280, 3) and image.dtype == np.uint8
    pixels = np.rint(camera.project(keypoints[50])).astype(int)
    colours = image[pixels[:, 1], pixels[:, 0]].astype(float)
    # Every keypoint is covered by skin (B < G < R), the empty background stays plain grey.
    assert np.all((colours[:, 2] > colours[:, 1]) & (colours[:, 1] > colours[:, 0]))
    assert np.all(image[:40, :40] == 128)
    decoded = cv2.imdecode(np.frombuffer(encode_jpeg(image, 60), np.uint8), cv2.IMREAD_COLOR)
    assert decoded.shape == (720, 1280, 3)
    assert np.abs(decoded.astype(float) - image).mean() < 2.0  # quality 60 on a smooth image


# --------------------------------------------------------------------------------------------------
# Configuration


@pytest.mark.parametrize(
    ("changes", "option"),
    [
        ({"n_cameras": 1}, "n_cameras"),
        ({"n_frames": 0}, "n_frames"),
        ({"fps": 0.0}, "fps"),
        ({"fps": float("nan")}, "fps"),
        ({"seed": -1}, "seed"),
        ({"noise_px": -0.5}, "noise_px"),
        ({"outlier_fraction": 1.0}, "outlier_fraction"),
        ({"outlier_fraction": -0.1}, "outlier_fraction"),
        ({"dropout": 1.0}, "dropout"),
        ({"jitter_ms": -1.0}, "jitter_ms"),
        ({"jitter_ms": 2.0, "fps": 60.0}, "jitter_ms"),
        ({"motion": "wild"}, "motion"),
        ({"image_quality": 0}, "image_quality"),
        ({"hand_scale": 3.0}, "hand_scale"),
        ({"side": "middle"}, "side"),
        ({"images": "yes"}, "images"),
        ({"n_frames": 2.5}, "n_frames"),
    ],
)
def test_bad_configuration_raises_one_line_naming_the_option(changes, option):
    with pytest.raises(SimulationError, match=option) as error:
        SimulationConfig(**changes)
    assert "\n" not in str(error.value)


def test_configuration_round_trips_through_json():
    config = SimulationConfig(n_frames=12, motion="hard", side="left", images=True)
    assert SimulationConfig(**json.loads(config.to_json())) == config
    assert SimulationConfig(fps=30, seed=np.int64(0)).to_json() == SimulationConfig(fps=30.0).to_json()


# --------------------------------------------------------------------------------------------------
# Session files


@needs_session
def test_same_config_gives_identical_bytes(tmp_path):
    config = SimulationConfig(n_cameras=2, n_frames=12, images=True, seed=4)
    simulate_session(tmp_path / "a.mcap", config)
    simulate_session(tmp_path / "b.mcap", config)
    simulate_session(tmp_path / "c.mcap", dataclasses.replace(config, seed=5))
    first = (tmp_path / "a.mcap").read_bytes()
    assert first == (tmp_path / "b.mcap").read_bytes()
    assert first != (tmp_path / "c.mcap").read_bytes()


@needs_session
def test_session_round_trip(tmp_path):
    from mvcap.formats.session import Session

    config = SimulationConfig(n_cameras=3, n_frames=20, images=True, noise_px=2.0, outlier_fraction=0.1)
    path = tmp_path / "session.mcap"
    summary = simulate_session(path, config, extra_metadata={"command": "mvcap simulate -o session.mcap"})
    assert summary.file_bytes == path.stat().st_size and summary.n_images == 60
    session = Session.open(path)
    rig = make_rig(3, seed=0)
    assert session.rig.names == rig.names
    for name in rig.names:
        np.testing.assert_allclose(session.rig[name].K, rig[name].K, rtol=1e-12)
        np.testing.assert_allclose(session.rig[name].R, rig[name].R, atol=1e-12)
        np.testing.assert_allclose(session.rig[name].t, rig[name].t, atol=1e-12)
    metadata = session.metadata["mvcap.session"]
    assert SimulationConfig(**json.loads(metadata["config"])) == config
    assert metadata["generator"] == "mvcap.simulate" and metadata["seed"] == "0"
    assert metadata["command"] == "mvcap simulate -o session.mcap"

    frames = list(session.iter_frames())
    assert len(frames) == 20 and all(frame.complete for frame in frames)
    assert all(np.all(frame.source_frames == index) for index, frame in enumerate(frames))
    truth = list(session.iter_truth())
    assert [t.frame for t in truth] == list(range(20))
    for t in truth:
        expected = forward_kinematics(HAND, t.joints, t.palm_rotation, t.palm_translation)
        np.testing.assert_allclose(t.keypoints3d, expected, atol=1e-9)
    detection_truth = {(d.camera, d.frame): d for d in session.iter_detection_truth()}
    residuals = []
    for frame in frames:
        for c, name in enumerate(frame.cameras):
            expected = detection_truth[(name, frame.index)]
            inlier = np.isfinite(frame.points[c, :, 0]) & ~expected.outlier
            residuals.append(frame.points[c, inlier] - expected.points[inlier])
            assert np.all(np.isnan(frame.scores[c]) == np.isnan(frame.points[c, :, 0]))
    np.testing.assert_allclose(np.concatenate(residuals).std(), config.noise_px, rtol=0.15)
    for name in rig.names:
        images = list(session.iter_images(name))
        assert len(images) == 20 and all(fmt == "jpeg" for _, _, fmt in images)
        decoded = cv2.imdecode(np.frombuffer(images[0][1], np.uint8), cv2.IMREAD_COLOR)
        assert decoded.shape == (720, 1280, 3)


@needs_session
def test_session_rejects_a_rig_of_another_size(tmp_path):
    with pytest.raises(SimulationError, match="n_cameras"):
        simulate_session(tmp_path / "x.mcap", SimulationConfig(n_cameras=3, n_frames=2), rig=RIG)
    assert not (tmp_path / "x.mcap").exists()
