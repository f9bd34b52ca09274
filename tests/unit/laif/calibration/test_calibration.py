"""Calibration with a ChArUco board, without hardware: the board rendered from known camera poses.

The simulated camera is the ZED 2 at HD720 with its factory distortion
(``ZED2_HD720``). The intrinsics come back within 0.5 % from 15 rendered
views; the hand-eye transform within 1 mm and 0.1 deg from 12 views taken by
a fake robot that moves through the planned poses with the camera mounted a
few millimetres and degrees off the nominal mount; the command line writes
only its section of a settings file and names a damaged input in one line.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

cv2 = pytest.importorskip("cv2")

from laif.calibration import transforms as tf  # noqa: E402
from laif.calibration.errors import CalibrationError  # noqa: E402
from laif.calibration.hand_eye import METHODS, Pair, solve  # noqa: E402
from laif.calibration.images import folder_images, write_image  # noqa: E402
from laif.calibration.intrinsics import calibrate, check_factory  # noqa: E402
from laif.calibration.pairs import build_pairs, load_pairs  # noqa: E402
from laif.calibration.plan import PlanSettings, flange_pose, plan  # noqa: E402
from laif.calibration.render import Renderer, intrinsics_views  # noqa: E402
from laif.calibration.settings_file import write_section  # noqa: E402
from laif.calibration.synthetic import TRUE_HAND_EYE, board_on_table  # noqa: E402
from laif.common.reference import REFERENCE_STARTS, ZED2_HD720  # noqa: E402
from laif.services.robot_bridge.kinematics import UR5eKinematics  # noqa: E402
from support.calibration import BOARD, NOMINAL, FakeCell, run_main  # noqa: E402

REPO = Path(__file__).resolve().parents[4]


@pytest.fixture(scope="module")
def intrinsics_folder(renderer: Renderer, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """15 views of the board, as a person shows it to the camera (centre, edges, corners, tilted)."""
    folder = tmp_path_factory.mktemp("intrinsics")
    for index, camera_from_board in enumerate(intrinsics_views(BOARD.board(), ZED2_HD720, 15, seed=7)):
        write_image(folder / f"view_{index:02d}.png", renderer.render(camera_from_board, seed=index))
    return folder


# -- the board and the renderer ----------------------------------------------------------------------------


def test_the_board_image_puts_each_corner_where_its_3d_point_says() -> None:
    board = BOARD.board()
    image = board.image(pixels_per_square=100)
    assert image.shape == (5 * 100 + 100, 7 * 100 + 100)
    detection = board.detect(cv2.GaussianBlur(image, (0, 0), 1.0))
    assert detection.count == board.corner_count == 24
    expected = 50 - 0.5 + detection.points[:, :2] / BOARD.square_m * 100
    assert np.abs(detection.pixels - expected).max() < 0.01


def test_a_rendered_view_shows_the_corners_where_the_camera_model_projects_them(renderer: Renderer) -> None:
    board = BOARD.board()
    # Tilted, turned, off-centre: the distortion bends the board's edges.
    camera_from_board = tf.invert(
        tf.look_at(BOARD.centre_m + np.array([0.18, 0.1, -0.32]), BOARD.centre_m, up=(0.0, -1.0, 0.0), roll_rad=0.4)
    )
    image = renderer.render(camera_from_board, seed=3)
    assert image.shape == (720, 1280) and image.dtype == np.uint8
    detection = board.detect(image)
    assert detection.count == 24
    errors = np.linalg.norm(detection.pixels - renderer.project(camera_from_board)[detection.ids], axis=1)
    assert np.sqrt(np.mean(errors**2)) < 0.1 and errors.max() < 0.25
    # Seeded: the same view twice is the same image; another seed is other noise.
    assert np.array_equal(renderer.render(camera_from_board, seed=3), image)
    assert not np.array_equal(renderer.render(camera_from_board, seed=4), image)


# -- intrinsics --------------------------------------------------------------------------------------------


def test_the_intrinsics_come_back_within_half_a_percent(intrinsics_folder: Path) -> None:
    result = calibrate(BOARD.board(), folder_images(intrinsics_folder))
    assert result.views_used == 15 and (result.width_px, result.height_px) == (1280, 720)
    for name in ("fx_px", "fy_px", "cx_px", "cy_px"):
        relative = abs(getattr(result, name) - getattr(ZED2_HD720, name)) / getattr(ZED2_HD720, name)
        assert relative < 0.005, (name, getattr(result, name), relative)
        assert relative < 0.002, (name, relative)  # measured: 0.004-0.06 %
    k1, k2, p1, p2, _k3 = result.distortion_k1_k2_p1_p2_k3
    true_k1, true_k2, true_p1, true_p2, _ = ZED2_HD720.distortion_k1_k2_p1_p2_k3
    assert abs(k1 - true_k1) < 0.002 and abs(k2 - true_k2) < 0.003
    assert abs(p1 - true_p1) < 3e-4 and abs(p2 - true_p2) < 3e-4
    assert result.rms_px < 0.15 and result.coverage == 1.0
    assert all(view.used and view.rms_px is not None and view.rms_px < 0.2 for view in result.views)


def test_a_factory_calibration_is_checked_against_the_board(intrinsics_folder: Path) -> None:
    images = list(folder_images(intrinsics_folder))
    good = check_factory(images, ZED2_HD720, BOARD.board())
    assert good.views_used == 15 and good.rms_px < 0.15
    # 1 % on the focal lengths and 4 px on the centre: each view's pose absorbs part of it (measured 0.15 px RMS,
    # 0.59 px at most, against 0.05 and 0.24 px), so the largest error is the telling figure.
    wrong = ZED2_HD720.model_copy(
        update={"fx_px": ZED2_HD720.fx_px * 1.01, "fy_px": ZED2_HD720.fy_px * 1.01, "cx_px": ZED2_HD720.cx_px + 4.0}
    )
    bad = check_factory(images, wrong, BOARD.board())
    assert bad.rms_px > 2.5 * good.rms_px and bad.max_px > 2 * good.max_px
    # The distortion left out (a rectified camera's calibration used on raw images): 0.8 px RMS, 3 px at most.
    undistorted = check_factory(
        images, ZED2_HD720.model_copy(update={"distortion_k1_k2_p1_p2_k3": (0.0,) * 5}), BOARD.board()
    )
    assert undistorted.rms_px > 0.5 and undistorted.max_px > 2.0


def test_too_few_views_of_the_board_is_an_error_that_says_so(renderer: Renderer) -> None:
    blank = [(f"empty_{i}.png", np.full((720, 1280), 128, np.uint8)) for i in range(6)]
    with pytest.raises(CalibrationError, match="only 0 of 6 views show the board"):
        calibrate(BOARD.board(), blank)


# -- hand-eye ----------------------------------------------------------------------------------------------


def test_the_plan_reaches_its_camera_poses_within_the_limits() -> None:
    settings = PlanSettings()
    planned = plan(settings, REFERENCE_STARTS[0], NOMINAL)
    assert len(planned.poses) == settings.poses and planned.left_out == []
    kinematics = UR5eKinematics(NOMINAL)
    centre = np.array(settings.board_centre_m)
    for pose in planned.poses:
        position, rotation = kinematics.camera_pose(pose.joints_rad)
        assert np.allclose(position, pose.camera_translation_m, atol=1e-5)
        assert abs(np.linalg.norm(position - centre) - settings.distance_m) < 1e-5
        # Looking at the board's centre, from within the cap, above the minimum height.
        towards = (centre - position) / np.linalg.norm(centre - position)
        assert np.degrees(np.arccos(np.clip(rotation[:, 2] @ towards, -1.0, 1.0))) < 0.01
        assert np.degrees(np.arccos((position - centre)[2] / settings.distance_m)) <= settings.cap_deg + 1e-6
        assert position[2] > settings.min_camera_height_m
        assert np.all(np.abs(pose.joints_rad) < 2 * np.pi - settings.joint_margin_rad)


def test_the_hand_eye_transform_comes_back_within_1_mm_and_0_1_deg(recorded: tuple[Path, FakeCell, list]) -> None:
    path, cell, joints = recorded
    assert cell.moves == [tuple(q) for q in joints]  # the fake robot was moved through the plan, in order
    pairs_file = load_pairs(path)
    assert [p.joints_rad for p in pairs_file.pairs] == [tuple(q) for q in joints]
    pairs, views = build_pairs(pairs_file, path.parent, BOARD.board(), ZED2_HD720)
    assert len(pairs) == len(joints) >= 10 and all(view.used for view in views)
    result = solve(pairs, ZED2_HD720)
    solved = {m.method: m for m in result.methods if not m.error}
    assert {"tsai", "park", "daniilidis", "refined"} <= set(solved)
    for method in solved.values():
        distance, angle = tf.difference(method.transform(), TRUE_HAND_EYE)
        assert distance < 1e-3 and angle < 0.1, (method.method, distance, angle)
        # Measured: 0.03-0.08 mm, 0.005-0.01 deg.
        assert distance < 2e-4 and angle < 0.02, (method.method, distance, angle)
    distance, angle = tf.difference(result.transform(), TRUE_HAND_EYE)
    assert result.method == "refined" and distance < 1e-3 and angle < 0.1
    # The methods agree, the board did not move, and the corners reproject within the detection's noise.
    assert result.spread_translation_mm < 0.2 and result.spread_rotation_deg < 0.02
    assert result.residual_translation_mm < 0.2 and result.residual_rotation_deg < 0.05
    assert result.reprojection_rms_px is not None and result.reprojection_rms_px < 0.1
    board_distance, board_angle = tf.difference(
        tf.from_quat(result.board_translation_m, result.board_quat_wxyz), cell.base_from_board
    )
    assert board_distance < 1e-3 and board_angle < 0.1
    assert len(result.views) == len(pairs)


def test_poses_that_do_not_turn_the_flange_are_refused() -> None:
    board = board_on_table(BOARD, (0.27, 0.15, 0.0))
    rotation = tf.look_at((0.27, 0.15, 0.4), (0.27, 0.15, 0.0), up=(1.0, 0.0, 0.0))[:3, :3]
    pairs = []
    for i, offset in enumerate(np.linspace(-0.05, 0.05, 5)):
        flange = tf.make(rotation, (0.27 + offset, 0.15, 0.3))
        pairs.append(Pair(f"pose {i}", flange, tf.invert(flange @ TRUE_HAND_EYE) @ board))
    with pytest.raises(CalibrationError, match="turned by only 0.0 deg"):
        solve(pairs, method="park")
    with pytest.raises(CalibrationError, match="only 2 pairs"):
        solve(pairs[:2], method="park")


def test_every_opencv_method_is_tried_and_a_failing_one_is_reported(recorded: tuple[Path, FakeCell, list]) -> None:
    path, _cell, _joints = recorded
    pairs, _views = build_pairs(load_pairs(path), path.parent, BOARD.board(), ZED2_HD720)
    result = solve(pairs, ZED2_HD720, method="park")
    assert [m.method for m in result.methods] == list(METHODS)
    for method in result.methods:  # Andreff fails on noisy data in OpenCV 5.1 (opencv#17986): said, not raised
        assert bool(method.error) != (method.translation_m is not None)
        assert "\n" not in method.error and "calibration_handeye.cpp" not in method.error
    assert result.method == "park"


# -- the command line: settings files and damaged inputs ----------------------------------------------------


def _other_lines(text: str, section: str) -> str:
    """The file's lines outside ``[section]`` (up to the next header), without trailing blank lines."""
    lines, inside = [], False
    for line in text.splitlines():
        if line.startswith("["):
            inside = line.strip() == f"[{section}]"
        if not inside:
            lines.append(line)
    return "\n".join(lines).rstrip()


def test_calibrate_intrinsics_writes_only_the_intrinsics_section(
    intrinsics_folder: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    settings = tmp_path / "perception.toml"
    shutil.copy(REPO / "deploy/lab/perception.toml", settings)
    before = settings.read_text()
    assert (
        run_main(
            [
                "calibrate",
                "intrinsics",
                "--images",
                str(intrinsics_folder),
                "--write",
                str(settings),
                "--check",
                "zed2-hd720",
                "--json",
            ]
        )
        == 0
    )
    report = json.loads(capsys.readouterr().out)
    assert report["written"] == {"file": str(settings), "section": "intrinsics", "created": False}
    assert report["check"]["rms_px"] < 0.15
    after = settings.read_text()
    assert _other_lines(after, "intrinsics") == before.rstrip()  # every other line, comments included
    from laif.common.service import load_settings
    from laif.services.perception.settings import PerceptionSettings

    loaded = load_settings(PerceptionSettings, "perception", settings).intrinsics
    assert loaded is not None and loaded.width_px == 1280
    assert abs(loaded.fx_px - ZED2_HD720.fx_px) / ZED2_HD720.fx_px < 0.005
    assert loaded.fx_px == round(report["intrinsics"]["fx_px"], 4)
    # A second calibration replaces the section instead of adding one.
    assert run_main(["calibrate", "intrinsics", "--images", str(intrinsics_folder), "--write", str(settings)]) == 0
    assert settings.read_text().count("[intrinsics]") == 1 + before.count("[intrinsics]")
    assert "wrote [intrinsics] to" in capsys.readouterr().out


def test_calibrate_hand_eye_writes_only_the_hand_eye_section(
    recorded: tuple[Path, FakeCell, list], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    path, _cell, _joints = recorded
    settings = tmp_path / "robot_bridge.toml"
    shutil.copy(REPO / "deploy/lab/robot_bridge.toml", settings)
    before = settings.read_text()
    assert run_main(["calibrate", "hand-eye", "--pairs", str(path), "--write", str(settings)]) == 0
    out = capsys.readouterr().out
    assert "spread of the methods" in out and f"wrote [hand_eye] to {settings}" in out
    assert _other_lines(settings.read_text(), "hand_eye") == _other_lines(before, "hand_eye")
    from laif.common.service import load_settings
    from laif.services.robot_bridge.config import RobotBridgeSettings

    hand_eye = load_settings(RobotBridgeSettings, "robot-bridge", settings).hand_eye
    distance, angle = tf.difference(tf.from_quat(hand_eye.translation_m, hand_eye.quat_wxyz), TRUE_HAND_EYE)
    assert distance < 1e-3 and angle < 0.1
    # The bridge's kinematics with the written transform put the camera where it really is.
    q = REFERENCE_STARTS[1]
    position, _rotation = UR5eKinematics((hand_eye.translation_m, hand_eye.quat_wxyz)).camera_pose(q)
    assert np.linalg.norm(position - (flange_pose(UR5eKinematics(), q) @ TRUE_HAND_EYE)[:3, 3]) < 1e-3


def test_calibrate_hand_eye_plan_prints_and_saves_the_poses(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    saved = tmp_path / "plan.json"
    assert (
        run_main(
            [
                "calibrate",
                "hand-eye",
                "--plan",
                "--settings",
                str(REPO / "deploy/lab/robot_bridge.toml"),
                "--poses",
                "10",
                "--save-plan",
                str(saved),
            ]
        )
        == 0
    )
    out = capsys.readouterr().out
    document = json.loads(saved.read_text())
    # With the board at the pivot, 0.31 m from the base's axis, one of the 10 poses is out of the arm's reach.
    planned, left_out = len(document["poses"]), len(document["left_out"])
    assert planned + left_out == 10 and planned >= 8 and len(document["poses"][0]["joints_rad"]) == 6
    assert out.startswith(f"{planned} poses on a 30 deg cap at 0.4 m") and out.count("  pose ") == planned
    assert out.count("  left out: pose ") == left_out


def test_a_damaged_pairs_or_settings_file_is_one_line_that_names_it(
    recorded: tuple[Path, FakeCell, list], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pairs_path, _cell, _joints = recorded
    # A pairs file cut off mid-way.
    pairs = tmp_path / "pairs.json"
    pairs.write_text(pairs_path.read_text()[:300])
    assert run_main(["calibrate", "hand-eye", "--pairs", str(pairs)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"laif calibrate: error: pairs file {pairs} is not valid JSON: line" in err
    # A pair without a pose.
    pairs.write_text(json.dumps({"pairs": [{"image": "pose_00.png"}]}))
    assert run_main(["calibrate", "hand-eye", "--pairs", str(pairs)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"pairs file {pairs}: pairs.0: " in err and "joints_rad" in err
    # A settings file to write into that is not TOML: refused before anything is written.
    settings = tmp_path / "robot_bridge.toml"
    settings.write_text("[hand_eye\ntranslation_m = [0, 0, 0.1]\n")
    assert run_main(["calibrate", "hand-eye", "--pairs", str(pairs_path), "--write", str(settings)]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and f"settings file {settings} is not valid TOML" in err, err
    assert settings.read_text() == "[hand_eye\ntranslation_m = [0, 0, 0.1]\n"


def test_a_section_is_appended_when_missing_and_a_dotted_one_is_refused(tmp_path: Path) -> None:
    settings = tmp_path / "perception.toml"
    settings.write_text('cell = "lab1"  # the cell\n\n[source]\ntype = "opencv"\n')
    write_section(settings, "intrinsics", {"fx_px": 500.0, "width_px": 640}, ["a comment"])
    assert settings.read_text() == (
        'cell = "lab1"  # the cell\n\n[source]\ntype = "opencv"\n\n'
        "[intrinsics]\n# a comment\nfx_px = 500.0\nwidth_px = 640\n"
    )
    dotted = tmp_path / "dotted.toml"
    dotted.write_text("hand_eye.translation_m = [0.0, 0.0, 0.1]\n")
    with pytest.raises(CalibrationError, match="dotted keys or an inline table"):
        write_section(dotted, "hand_eye", {"translation_m": [0.0, 0.0, 0.2]})
    assert dotted.read_text() == "hand_eye.translation_m = [0.0, 0.0, 0.1]\n"
