"""``station calibrate``: check calibration files, calibrate the stereo rig, run the hand-eye routine.

Solvers live in ``station.calibration``; this module only parses arguments, prints and writes files, and
imports the heavy parts inside the handlers so ``station --help`` stays cheap.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

import numpy as np

from station.cli._output import emit_json


def _summary(path: str) -> dict[str, Any]:
    from station.calibration.files import load_hand_eye, load_stereo, read_yaml_mapping
    from station.errors import ErrorCode, FileFieldError
    from station.geometry import matrix_to_pose, rotation_angle_rad

    doc = read_yaml_mapping(path)
    if "cam2tcp" in doc:
        he = load_hand_eye(path)
        pose = matrix_to_pose(he.cam2tcp)
        return {
            "kind": "hand-eye",
            "file": path,
            "method": he.method,
            "cam2tcp_translation_mm": pose[:3],
            "cam2tcp_rotation_deg": float(np.degrees(rotation_angle_rad(he.cam2tcp[:3, :3]))),
            "residuals": he.residuals,
        }
    if "left" in doc or "R" in doc:
        st = load_stereo(path)
        rig = st.rig
        return {
            "kind": "stereo",
            "file": path,
            "image_size": list(st.image_size_px),
            "rms_px": st.rms_px,
            "baseline_mm": rig.baseline_mm,
            "focal_left_px": [rig.left.K[0, 0], rig.left.K[1, 1]],
            "focal_right_px": [rig.right.K[0, 0], rig.right.K[1, 1]],
            "convergence_deg": float(np.degrees(rotation_angle_rad(rig.R))),
        }
    raise FileFieldError(
        path,
        "<top level>",
        "a stereo file (left, right, R, T) or a hand-eye file (cam2tcp)",
        code=ErrorCode.CALIB,
    )


def _check(args: argparse.Namespace) -> int:
    summary = _summary(args.file)
    if args.json:
        emit_json(summary)
    else:
        for key, value in summary.items():
            print(f"{key:24s} {np.round(value, 4).tolist() if isinstance(value, np.ndarray) else value}")
    return 0


def _stereo(args: argparse.Namespace) -> int:
    from station.calibration.boards import parse_board
    from station.calibration.files import save_stereo
    from station.calibration.stereo import calibrate_stereo_dir
    from station.errors import CalibrationError

    board = parse_board(args.board)
    result = calibrate_stereo_dir(args.images, board, joint_refinement=args.joint_refinement)
    doc = result.to_dict()
    if args.truth:
        from station.calibration.files import load_stereo
        from station.calibration.stereo import error_vs_truth

        doc["error_vs_truth"] = error_vs_truth(result.rig, load_stereo(args.truth).rig)
    written = None
    if (result.status != "fail" or args.force) and args.out:
        written = str(save_stereo(args.out, result.calibration(source=str(args.images))))
    doc["file"] = written
    if args.json:
        emit_json(doc)
    else:
        for key in ("rms_px", "rectified_dy_rms_px", "rectified_dy_max_px", "baseline_mm", "status", "file"):
            print(f"{key:24s} {doc[key]}")
        for name, check in doc["checks"].items():
            print(f"  {name:22s} {check['value']:.4f} ({check['status']})")
        if doc["flagged_views"]:
            print(f"flagged views            {', '.join(doc['flagged_views'])}")
    if result.status == "fail" and not args.force:
        failed = [k for k, c in result.checks.items() if c.status == "fail"]
        raise CalibrationError(
            f"stereo calibration not accepted ({', '.join(failed)} over the limit); file not written, "
            "recapture the flagged views or pass --force",
            detail={"checks": doc["checks"]},
        )
    return 0


def _print_hand_eye(doc: dict[str, Any]) -> None:
    print(f"{'method':24s} {doc['method']}")
    print(f"{'status':24s} {doc['status']}")
    for name, check in doc["checks"].items():
        print(f"  {name:30s} {check['value']:.4f} ({check['status']})")
    if "error_vs_truth_mm" in doc:
        print(
            f"{'error vs truth':24s} {doc['error_vs_truth_mm']:.3f} mm, {doc['error_vs_truth_deg']:.4f} deg"
        )
    if doc.get("dropped_poses"):
        print(f"{'dropped poses':24s} {', '.join(doc['dropped_poses'])}")
    print(f"{'file':24s} {doc.get('file')}")


def _finish_hand_eye(
    args: argparse.Namespace, result: Any, doc: dict[str, Any], source: str, board: Any
) -> int:
    from station.calibration.files import save_hand_eye
    from station.calibration.hand_eye import hand_eye_file
    from station.errors import CalibrationError

    written = None
    if args.out and (result.status != "fail" or args.force):
        written = str(save_hand_eye(args.out, hand_eye_file(result, source, board)))
    doc["file"] = written
    if args.json:
        emit_json(doc)
    else:
        _print_hand_eye(doc)
    if result.status == "fail" and not args.force:
        failed = [k for k, c in result.checks.items() if c.status == "fail"]
        raise CalibrationError(
            f"hand-eye calibration not accepted ({', '.join(failed)} over the limit); file not written, "
            "see the per-pose residuals, recapture or pass --force",
            detail={"checks": doc["checks"]},
        )
    return 0


def _hand_eye(args: argparse.Namespace) -> int:
    from station.calibration.boards import parse_board
    from station.calibration.files import load_hand_eye, load_stereo
    from station.errors import InputError

    board = parse_board(args.board) if args.board else None
    stereo = load_stereo(args.stereo) if args.stereo else None
    truth = load_hand_eye(args.truth).cam2tcp if args.truth else None
    if args.from_samples:
        from station.calibration.hand_eye import solve_samples_dir

        result, rejected, loaded = solve_samples_dir(
            args.from_samples, board=board, stereo=stereo, refine=args.refine, truth_cam2tcp=truth
        )
        doc = result.to_dict()
        doc["samples_dir"] = str(loaded.dir)
        doc["rejected_samples"] = rejected
        return _finish_hand_eye(args, result, doc, str(loaded.dir), loaded.board)
    if not args.config:
        raise InputError("calibrate hand-eye: give --config CELL (run the routine) or --from-samples DIR")
    return _hand_eye_online(args, board, stereo, truth)


def _hand_eye_online(args: argparse.Namespace, board: Any, stereo: Any, truth: Any) -> int:
    import datetime as dt
    from pathlib import Path

    from station.calibration.hand_eye import CaptureSettings, run_hand_eye
    from station.calibration.pose_plan import KinematicIK, PlanSettings
    from station.config import build_device, load_config
    from station.errors import ConfigError, InputError
    from station.run.session import apply_tool_offset

    if board is None:
        raise InputError("calibrate hand-eye --config: give the board with --board")
    loaded = load_config(args.config)
    cfg = loaded.config
    stereo_cal, he_cal = loaded.load_calibration()
    stereo = stereo or stereo_cal
    stamp = dt.datetime.now(dt.UTC).strftime("%Y%m%dT%H%M%SZ")
    samples = Path(args.samples) if args.samples else loaded.folder / "hand_eye_samples" / stamp
    devices: list[Any] = []
    sim = None
    try:
        if args.sim:
            from station.run.simcell import SimCellProcess

            if loaded.config.simulator is None:
                raise ConfigError(f"{loaded.path}: field 'simulator': expected a section to use --sim")
            sim = SimCellProcess(loaded, samples.parent / f"sim-cell-{stamp}.log")
            loaded = loaded.with_device_params(sim.start())
            cfg = loaded.config
            if truth is None and he_cal.method == "truth":  # the simulated cell's file holds the truth
                truth = he_cal.cam2tcp
        robot = build_device("robot", cfg.devices.robot)
        devices.append(robot)
        apply_tool_offset(robot, cfg)  # cam2tcp is solved for, and later used with, this TCP
        io = build_device("io_board", cfg.devices.io_board)
        devices.append(io)
        camera = build_device("camera", cfg.devices.camera)
        devices.append(camera)
        routine = run_hand_eye(
            robot,
            io,
            camera,
            stereo=stereo,
            board=board,
            cam2tcp_nominal=he_cal.cam2tcp,
            samples_dir=samples,
            plan_settings=PlanSettings(count=args.poses),
            capture=CaptureSettings(settle_s=args.settle_s),
            ik=KinematicIK(cfg.robot.model, cfg.tcp2flange),
            refine=args.refine,
            truth_cam2tcp=truth,
            progress=None if args.json else print,
        )
    finally:
        for dev in reversed(devices):
            try:
                dev.close()
            except Exception as exc:  # each failure on the way out is reported on its own
                print(f"station calibrate: closing {type(dev).__name__} failed: {exc}", file=sys.stderr)
        if sim is not None:
            sim.stop()
    doc = routine.result.to_dict()
    doc["samples_dir"] = str(routine.samples_dir)
    doc["rejected_samples"] = routine.rejected
    doc["plan"] = {
        "poses": len(routine.plan.poses),
        "warnings": routine.plan.warnings,
        "rejected": routine.plan.rejected,
    }
    return _finish_hand_eye(args, routine.result, doc, str(routine.samples_dir), board)


def register(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    p = sub.add_parser("calibrate", help="stereo and hand-eye calibration")
    verbs = p.add_subparsers(dest="calibrate_verb", metavar="ACTION", required=True)
    check = verbs.add_parser("check", help="validate a stereo or hand-eye calibration file and summarise it")
    check.add_argument("file", help="stereo.yaml or hand_eye.yaml")
    check.add_argument("--json", action="store_true", help="print one JSON document")
    check.set_defaults(handler=_check)

    stereo = verbs.add_parser(
        "stereo",
        help="calibrate the stereo rig from board image pairs (Zhang)",
        description="Pairs are found by name (left01.png with right01.png, 000001_left.png with "
        "000001_right.png, left/x.png with right/x.png).",
    )
    stereo.add_argument("--images", required=True, help="folder of left/right board images")
    stereo.add_argument(
        "--board",
        required=True,
        help="chessboard:COLSxROWS:SQUARE_MM (inner corners) or charuco:COLSxROWS:SQUARE_MM:MARKER_MM[:DICT]",
    )
    stereo.add_argument("--out", help="write the stereo calibration file (YAML) here")
    stereo.add_argument(
        "--joint-refinement", action="store_true", help="refine intrinsics and extrinsics jointly at the end"
    )
    stereo.add_argument("--force", action="store_true", help="write the file even when a check fails")
    stereo.add_argument("--truth", help="the true stereo file (simulation): report the error against it")
    stereo.add_argument("--json", action="store_true", help="print one JSON document")
    stereo.set_defaults(handler=_stereo)

    he = verbs.add_parser(
        "hand-eye",
        help="eye-in-hand calibration: run the automated routine, or re-solve saved samples",
        description="With --config the robot moves itself around the board (start with the whole board in "
        "view of both cameras), saves every raw sample and solves; with --from-samples the saved samples are "
        "solved again offline.",
    )
    src = he.add_mutually_exclusive_group(required=True)
    src.add_argument("--config", help="cell config (devices, calibration files, robot model)")
    src.add_argument(
        "--from-samples",
        "--offline",
        dest="from_samples",
        metavar="DIR",
        help="solve a saved samples folder (samples.yaml + images)",
    )
    he.add_argument("--board", help="board spec (default for --from-samples: the one in samples.yaml)")
    he.add_argument("--poses", type=int, default=15, help="number of poses to plan (15-20 recommended)")
    he.add_argument("--samples", help="where to save the raw samples (default: next to the config)")
    he.add_argument("--settle-s", type=float, default=1.0, help="wait after each move before capturing (s)")
    he.add_argument(
        "--sim", action="store_true", help="start the config's simulated cell and calibrate against it"
    )
    he.add_argument("--stereo", help="stereo calibration to use instead of the one named by config/samples")
    he.add_argument("--truth", help="hand-eye file with the true cam2tcp (simulation): report the error")
    he.add_argument("--refine", action="store_true", help="joint refinement on the reprojection error")
    he.add_argument("--out", help="write the hand-eye calibration file (YAML) here")
    he.add_argument("--force", action="store_true", help="write the file even when a check fails")
    he.add_argument("--json", action="store_true", help="print one JSON document")
    he.set_defaults(handler=_hand_eye)
