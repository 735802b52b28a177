"""The ``labctl`` command line.

Every command returns an exit code; a :class:`~labctl.errors.UserError` anywhere below
becomes one line on stderr and exit 1 — a traceback is a bug.

Why this module is long (about 700 lines): it is the one parser of every subcommand (so
``--help`` and shell completion come from one place) with a thin handler per subcommand;
the work of each command lives in its own module (runner, resume, doctor, serve, export …).
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import os
import sys
from collections.abc import Callable, Sequence
from typing import Any, TextIO

from labctl import __version__
from labctl.completion import SHELLS
from labctl.errors import InvalidFileError, Problem, UserError

Handler = Callable[[argparse.Namespace, TextIO], int]


def _add_set(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY.PATH=VALUE",
        help="override a protocol value, validated like the file (repeatable)",
    )


# -- validate ------------------------------------------------------------------------------


def cmd_validate(args: argparse.Namespace, out: TextIO) -> int:
    from labctl import protocol as proto
    from labctl.predict import design_warnings

    results: list[dict[str, Any]] = []
    all_valid = True
    from labctl.lab import is_lab_data, load_lab

    for path in args.files:
        problems: list[Problem]
        derived: dict[str, float] | None = None
        warnings: list[str] = []
        kind = "protocol"
        try:
            _, data = proto.read_toml(path)
            if is_lab_data(data):
                kind = "lab"
                if args.overrides:
                    raise UserError(f"{path}: --set applies to protocol files, not lab files")
                load_lab(path)
            else:
                loaded = proto.load_protocol(path, args.overrides)
                derived = proto.derived(loaded.protocol)
                warnings = design_warnings(loaded.protocol)
            problems = []
        except InvalidFileError as exc:
            problems = list(exc.problems)
        except UserError as exc:
            problems = [Problem(path, "", str(exc).removeprefix(f"{path}: "))]
        all_valid &= not problems
        results.append(
            {
                "file": path,
                "kind": kind,
                "valid": not problems,
                "errors": [p.as_dict() for p in problems],
                "warnings": warnings,
                "derived": derived,
            }
        )
        if not args.json:
            if problems:
                for p in problems:
                    print(p, file=out)
            elif kind == "lab":
                print(f"{path}: valid lab file", file=out)
            else:
                assert derived is not None
                print(
                    f"{path}: valid (Pe = {derived['peclet']:.3g}, tau = {derived['tau_s']:.3g} s, "
                    f"creep slope {derived['creep_slope_deg_per_decade']:.3g} deg/decade)",
                    file=out,
                )
                for w in warnings:
                    print(f"{path}: warning: {w}", file=out)
    if args.json:
        json.dump(results, out, indent=2)
        out.write("\n")
    return 0 if all_valid else 1


# -- schema --------------------------------------------------------------------------------


def cmd_schema(args: argparse.Namespace, out: TextIO) -> int:
    from labctl.lab import lab_json_schema
    from labctl.protocol import json_schema

    json.dump(lab_json_schema() if args.lab else json_schema(), out, indent=2)
    out.write("\n")
    return 0


# -- protocols, completion -----------------------------------------------------------------


def cmd_protocols(args: argparse.Namespace, out: TextIO) -> int:
    from labctl.catalog import shipped_protocols

    shipped = shipped_protocols()
    if args.json:
        json.dump([s.as_dict() for s in shipped], out, indent=2)
        out.write("\n")
        return 0
    head = f"{'name':<20} {'beads':<16} {'fluid':<14} {'salt mol/L':>10} {'Pe':>5}"
    print(f"{head}  θ_start (deg)  record", file=out)
    for s in shipped:
        beads = f"{s.diameter_um:g} µm {s.material}"
        angles = ", ".join(f"{a:g}" for a in s.theta_start_deg)
        print(
            f"{s.name:<20} {beads:<16} {s.fluid:<14} {s.salt_mol_l:>10g} {s.peclet:>5.0f}  "
            f"{angles:<13}  "
            f"{s.frames} frames over {s.record_duration_s / 3600:g} h",
            file=out,
        )
    return 0


def cmd_completion(args: argparse.Namespace, out: TextIO) -> int:
    from labctl.completion import completion_script

    out.write(completion_script(build_parser(), args.shell))
    return 0


# -- plan ----------------------------------------------------------------------------------


def cmd_plan(args: argparse.Namespace, out: TextIO) -> int:
    from labctl.catalog import resolve_protocol
    from labctl.plan import RigTiming, format_plan, frame_bytes_estimate, make_plan
    from labctl.protocol import load_protocol

    p = load_protocol(resolve_protocol(args.protocol), args.overrides).protocol
    lab = _lab_for(args, default_sim=True)
    frame_bytes = frame_bytes_estimate(
        p.camera.image_quality, lab.lab.simulated, lab.lab.sim.render_scale
    )
    plan = make_plan(p, RigTiming.for_lab(lab.lab), frame_bytes)
    start = dt.datetime.now().astimezone()
    if args.json:
        doc = plan.as_dict(start)
        doc["lab"] = lab.source
        json.dump(doc, out, indent=2)
        out.write("\n")
    else:
        print(f"plan for lab {lab.source} ({lab.lab.lab.description})", file=out)
        print(format_plan(plan, start), file=out)
    return 0


# -- predict -------------------------------------------------------------------------------


def cmd_predict(args: argparse.Namespace, out: TextIO) -> int:
    from labctl import predict
    from labctl.catalog import resolve_protocol
    from labctl.protocol import load_protocol

    p = load_protocol(resolve_protocol(args.protocol), args.overrides).protocol
    return predict.run(p, tuple(args.angle or ()), args.json, out)


def cmd_run(args: argparse.Namespace, out: TextIO) -> int:
    from labctl.runlog import run_output, run_summary

    with run_output(out, args.log, args.json) as io:
        code = _run(args, io.text, io.reporter, io.on_end)
    if args.json and io.ended:
        json.dump(run_summary(io.ended[0]), out, indent=2)
        out.write("\n")
    return code


def _run(args: argparse.Namespace, out: TextIO, reporter: Any, on_end: Any) -> int:
    from pathlib import Path

    from labctl.catalog import resolve_protocol
    from labctl.protocol import load_protocol
    from labctl.runner import RunRequest, run_experiment

    loaded = load_protocol(resolve_protocol(args.protocol), args.overrides)
    lab = _lab_for(args, default_sim=True)
    if args.through_drivers and not lab.lab.simulated:
        raise UserError("--through-drivers runs the real drivers on simulated hardware: use --sim")
    if args.through_drivers:
        print(
            "labctl run: simulated rig through the real drivers (pipython ↔ C-867 emulator, "
            f"python-gphoto2 ↔ virtual camera), time × {args.time_scale:g}",
            file=out,
        )
    elif lab.lab.simulated:
        how = "no lab file given: " if args.lab is None and not args.sim else ""
        print(
            f"labctl run: {how}simulated rig (seed {args.seed}), no hardware is touched", file=out
        )
    else:
        print(f"labctl run: lab {lab.lab.lab.name} ({lab.source})", file=out)
    req = RunRequest(
        protocol=loaded,
        lab=lab,
        out_dir=Path(args.out),
        seed=args.seed,
        through_drivers=args.through_drivers,
        time_scale=args.time_scale,
        command_line=" ".join(["labctl", *sys.argv[1:]]),
    )
    return run_experiment(req, reporter, out, on_end=on_end)


# -- show ----------------------------------------------------------------------------------


def _liveness(run: Any) -> Any:
    """For a run file left ``running``: what its progress file says (stalled or not)."""
    from labctl.progress import judge, read_progress
    from labctl.store import run_dir_path

    if run.status != "running":
        return None
    return judge(None, read_progress(run_dir_path(run.path)), dt.datetime.now(dt.UTC))


def _show_lines(run: Any, liveness: Any = None) -> list[str]:
    import tomllib

    import numpy as np

    status = run.status if liveness is None else liveness.status
    lines = [
        f"{run.path}",
        f"  status     {status}" + (f" ({run.reason})" if run.reason else ""),
    ]
    if liveness is not None and liveness.status == "stalled":
        age = liveness.heartbeat_age_s
        since = f"for {age:.0f} s" if age is not None else "ever"
        lines.append(
            f"  note       no heartbeat {since} and the writer is gone: "
            f"`labctl recover {run.path}` closes it as interrupted"
        )
    elif run.crashed:
        lines.append("  note       the writer did not close this file (killed or crashed)")
    try:
        batch = tomllib.loads(run.protocol_text).get("batch", {}).get("name", "?")
    except tomllib.TOMLDecodeError:
        batch = "?"
    lines.append(f"  protocol   {batch}")
    lines.append(f"  started    {run.start_time}   ended {run.end_time or '-'}")
    kind = f"simulated (seed {run.seed})" if run.simulated else "real rig"
    lines.append(f"  rig        {kind}")
    for name, ident in (("stage", run.stage_identity), ("camera", run.camera_identity)):
        text = ", ".join(
            f"{ident[k]}" for k in ("model", "serial", "firmware", "stage") if ident.get(k)
        )
        lines.append(f"  {name:<10} {text or '-'}")
    for av in run.avalanches:
        dur = float(av.time_s[-1]) if av.n_frames else 0.0
        lines.append(
            f"  avalanche {av.index}: θ_start {av.theta_start_deg:+g} deg, {av.n_frames} frames "
            f"over {dur:.0f} s, started {av.start_time}"
        )
        if av.n_frames:
            last = av.theta_deg[-1]
            finite = np.isfinite(last)
            if finite.any():
                lines.append(
                    f"    last θ    {np.mean(last[finite]):.3f} ± {np.std(last[finite]):.3f} deg "
                    f"over {int(finite.sum())} drums"
                )
            counts = {k: v for k, v in av.quality_counts().items() if v}
            lines.append("    quality   " + ", ".join(f"{k} {v}" for k, v in counts.items()))
            if av.theta_true_deg is not None:
                err = av.theta_deg - av.theta_true_deg
                good = np.isfinite(err)
                if good.any():
                    rms = float(np.sqrt(np.mean(err[good] ** 2)))
                    bias = float(np.mean(err[good]))
                    lines.append(f"    vs truth  RMS {rms:.4f} deg, bias {bias:+.4f} deg")
    return lines


def cmd_show(args: argparse.Namespace, out: TextIO) -> int:
    from labctl.store import open_run

    with open_run(args.run) as run:
        report = run.verify() if args.verify else None
        liveness = _liveness(run)
        if args.json:
            doc = run.summary_dict()
            if liveness is not None:
                doc["status"] = liveness.status
                doc["alive"] = liveness.alive
                doc["heartbeat_age_s"] = liveness.heartbeat_age_s
            if report is not None:
                doc["verify"] = {
                    "ok": report.ok,
                    "frames_checked": report.frames_checked,
                    "bad_frames": [list(x) for x in report.bad_frames],
                    "journal_rows_checked": report.journal_rows_checked,
                    "journal_mismatches": [list(x) for x in report.journal_mismatches],
                    "journal_missing": [list(x) for x in report.journal_missing],
                }
            json.dump(doc, out, indent=2)
            out.write("\n")
        else:
            print("\n".join(_show_lines(run, liveness)), file=out)
            if report is not None:
                verdict = "ok" if report.ok else "DAMAGED"
                print(
                    f"  verify     {verdict}: {report.frames_checked} frames checked "
                    f"({len(report.bad_frames)} bad), {report.journal_rows_checked} rows "
                    f"against the journal ({len(report.journal_mismatches)} mismatches, "
                    f"{len(report.journal_missing)} missing)",
                    file=out,
                )
    return 0 if report is None or report.ok else 1


# -- export --------------------------------------------------------------------------------


def cmd_export(args: argparse.Namespace, out: TextIO) -> int:
    from labctl.export import run

    return run(args.run, args.csv, args.netcdf, args.avalanche, out)


# -- estimate ------------------------------------------------------------------------------


def cmd_estimate(args: argparse.Namespace, out: TextIO) -> int:
    from labctl.estimate.cli import run

    return run(
        list(args.images),
        args.json,
        args.zero,
        out,
        overlay_dir=args.overlay,
        drums_map=args.drums,
        write_drums=args.write_drums,
    )


# -- analyze -------------------------------------------------------------------------------


def cmd_analyze(args: argparse.Namespace, out: TextIO) -> int:
    from labctl.analysis.cli import run

    return run(list(args.runs), args.json, args.figures, out)


# -- lab selection -------------------------------------------------------------------------


def _lab_for(args: argparse.Namespace, default_sim: bool = False) -> Any:
    from labctl.lab import load_lab

    if getattr(args, "sim", False):
        if args.lab is not None:
            raise UserError("give either --lab or --sim, not both")
        return load_lab("sim")
    if args.lab is None:
        if default_sim:
            return load_lab("sim")
        raise UserError("give --lab LAB (rig, sim or a lab file) or --sim")
    return load_lab(args.lab)


def _add_lab(p: argparse.ArgumentParser) -> None:
    p.add_argument("--lab", metavar="LAB", help="lab file: rig, sim, or a path")
    p.add_argument("--sim", action="store_true", help="use the simulated rig (same as --lab sim)")


# -- stage ---------------------------------------------------------------------------------


def cmd_stage(args: argparse.Namespace, out: TextIO) -> int:
    from labctl import stagecmd

    return stagecmd.run(args, lambda: _lab_for(args), out, _command_line())


def _command_line() -> str:
    """This process's command, for the owner line of a device lock."""
    return " ".join(["labctl", *sys.argv[1:]])


# -- camera --------------------------------------------------------------------------------


def cmd_camera(args: argparse.Namespace, out: TextIO) -> int:
    from labctl import ownership

    loaded = _lab_for(args)
    device = ownership.camera_device(loaded.lab.camera)
    with ownership.claims([device], _command_line()):
        return _camera_action(args, loaded, out)


def _camera_action(args: argparse.Namespace, loaded: Any, out: TextIO) -> int:
    from pathlib import Path

    from labctl.rig import open_camera

    camera = open_camera(loaded.lab)
    with camera:
        if args.action == "info":
            ident = camera.identity().as_dict()
            if args.json:
                json.dump({"identity": ident}, out, indent=2)
                out.write("\n")
                return 0
            for k, v in ident.items():
                if v:
                    print(f"{k:<10} {v}", file=out)
            return 0
        frame = camera.capture()
        target = Path(
            args.out or f"capture-{frame.seq:04d}.{'jpg' if frame.format == 'jpeg' else 'bin'}"
        )
        try:
            target.write_bytes(frame.raw)
        except OSError as exc:
            raise UserError(f"{target}: cannot write: {exc.strerror or exc}") from None
        h, w = frame.pixels.shape[:2]
        print(f"{target}: {len(frame.raw)} bytes, {w} x {h} px", file=out)
    return 0


# -- doctor --------------------------------------------------------------------------------


def cmd_doctor(args: argparse.Namespace, out: TextIO) -> int:
    from pathlib import Path

    from labctl import doctor
    from labctl.lab import load_lab

    loaded = _lab_for(args) if args.lab is not None or args.sim else load_lab("rig")
    return doctor.run(loaded, args.protocol, Path(args.out), out)


# -- emulate -------------------------------------------------------------------------------


def cmd_emulate(args: argparse.Namespace, out: TextIO) -> int:
    from labctl.rig import serve_emulator

    return serve_emulator("tcp" if args.tcp is not None else "pty", args.tcp, out)


# -- recover -------------------------------------------------------------------------------


def cmd_recover(args: argparse.Namespace, out: TextIO) -> int:
    from pathlib import Path

    from labctl.lab import load_lab
    from labctl.recover import recover

    lab = load_lab(args.lab) if args.lab is not None else None
    return recover(Path(args.run), lab, out)


# -- resume --------------------------------------------------------------------------------


def cmd_resume(args: argparse.Namespace, out: TextIO) -> int:
    from pathlib import Path

    from labctl.report import TerminalReporter
    from labctl.resume import resume

    return resume(Path(args.run), args.lab, TerminalReporter(out), out)


# -- serve ---------------------------------------------------------------------------------


def cmd_serve(args: argparse.Namespace, out: TextIO) -> int:
    from pathlib import Path

    from labctl.serve import serve

    folders = [Path(d) for d in (args.dirs or ["runs"])]
    notify = None
    if args.lab is not None:
        from labctl.lab import load_lab

        notify = load_lab(args.lab).lab.notify
        if notify is None:
            raise UserError(f"{args.lab}: --lab is for its [notify] section, and it has none")
    return serve(folders, args.host, args.port, args.token, out, notify)


# -- parser --------------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="labctl",
        description="Instrument control and acquisition for creeping avalanches in micro-drums.",
    )
    parser.add_argument("--version", action="version", version=f"labctl {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("validate", help="check protocol and lab files; one line per problem")
    p.add_argument("files", nargs="+", metavar="FILE")
    p.add_argument("--json", action="store_true", help="machine-readable result per file")
    _add_set(p)
    p.set_defaults(handler=cmd_validate)

    p = sub.add_parser("schema", help="print the JSON schema of protocol (or lab) files")
    p.add_argument("--lab", action="store_true", help="the schema of lab files")
    p.set_defaults(handler=cmd_schema)

    p = sub.add_parser("protocols", help="list the shipped protocols (labctl run NAME)")
    p.add_argument("--json", action="store_true")
    p.set_defaults(handler=cmd_protocols)

    p = sub.add_parser("completion", help="print a shell completion script (bash, zsh)")
    p.add_argument("shell", choices=SHELLS)
    p.set_defaults(handler=cmd_completion)

    p = sub.add_parser("plan", help="print the timeline a run would follow (no hardware)")
    p.add_argument("protocol", metavar="PROTOCOL")
    p.add_argument("--json", action="store_true")
    _add_lab(p)
    _add_set(p)
    p.set_defaults(handler=cmd_plan)

    p = sub.add_parser(
        "predict", help="the model's θ(t) for a protocol's batch: times to angles and to flat"
    )
    p.add_argument("protocol", metavar="PROTOCOL")
    p.add_argument("--json", action="store_true")
    p.add_argument(
        "--angle",
        type=float,
        action="append",
        metavar="DEG",
        help="also the time to reach this |θ|, degrees (repeatable)",
    )
    _add_set(p)
    p.set_defaults(handler=cmd_predict)

    p = sub.add_parser("run", help="run an experiment: stir, sediment, zero, tilt, record")
    p.add_argument("protocol", metavar="PROTOCOL")
    _add_lab(p)
    p.add_argument("--out", default="runs", metavar="DIR", help="folder of the run file (runs)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated sample (0)")
    p.add_argument(
        "--through-drivers",
        action="store_true",
        help="simulated rig reached through the real drivers (emulator, virtual camera)",
    )
    p.add_argument(
        "--time-scale",
        type=float,
        default=100.0,
        metavar="N",
        help="simulated seconds per real second on rigs that talk to emulated devices in "
        "real time (--through-drivers, lab sim-c867) (100)",
    )
    p.add_argument("--json", action="store_true", help="one summary object on stdout at the end")
    p.add_argument("--log", metavar="FILE", help="also keep the terminal's lines in FILE")
    _add_set(p)
    p.set_defaults(handler=cmd_run)

    p = sub.add_parser(
        "show", help="summarise a run file: status, protocol, identities, avalanches"
    )
    p.add_argument("run", metavar="RUN.h5")
    p.add_argument("--json", action="store_true")
    p.add_argument(
        "--verify",
        action="store_true",
        help="check every frame's CRC-32 and every row against the journal (exit 1 if damaged)",
    )
    p.set_defaults(handler=cmd_show)

    p = sub.add_parser(
        "export", help="a run file's θ per frame as CSV or NetCDF (committed rows only)"
    )
    p.add_argument("run", metavar="RUN.h5")
    p.add_argument("--csv", metavar="FILE", help="CSV file, - for stdout (the default)")
    p.add_argument("--netcdf", metavar="FILE", help="netCDF-4 file")
    p.add_argument("--avalanche", type=int, metavar="N", help="only avalanche N (1, 2, ...)")
    p.set_defaults(handler=cmd_export)

    p = sub.add_parser(
        "analyze", help="the physics from run files: θ_c, creep slopes, α, τ, heat maps"
    )
    p.add_argument("runs", nargs="+", metavar="RUN.h5")
    p.add_argument("--json", action="store_true")
    p.add_argument("--figures", metavar="DIR", help="write PNG figures here (needs matplotlib)")
    p.set_defaults(handler=cmd_analyze)

    p = sub.add_parser("estimate", help="measure every drum's pile angle in images")
    p.add_argument("images", nargs="+", metavar="IMAGE", help="JPEG, PNG or TIFF drum photos")
    p.add_argument("--json", action="store_true")
    p.add_argument("--zero", metavar="IMAGE", help="flat-pile image: calibrate the camera roll")
    p.add_argument(
        "--overlay", metavar="DIR", help="write DIR/<image>.overlay.png: what the estimator saw"
    )
    p.add_argument("--drums", metavar="MAP", help="measure the drums of this drum map (JSON)")
    p.add_argument("--write-drums", metavar="MAP", help="save the drums found as a drum map (JSON)")
    p.set_defaults(handler=cmd_estimate)

    p = sub.add_parser("stage", help="operate the rotation stage: info, reference, move, stop")
    p.add_argument("action", choices=["info", "reference", "move", "stop"])
    p.add_argument("angle_deg", nargs="?", type=float, metavar="ANGLE", help="target, degrees")
    p.add_argument("--speed", dest="speed_deg_s", type=float, metavar="DEG_S", default=None)
    p.add_argument("--json", action="store_true", help="info as one JSON object")
    _add_lab(p)
    p.set_defaults(handler=cmd_stage)

    p = sub.add_parser("camera", help="operate the camera: info, capture")
    p.add_argument("action", choices=["info", "capture"])
    p.add_argument("--out", metavar="FILE", help="where capture writes the image")
    p.add_argument("--json", action="store_true", help="info as one JSON object")
    _add_lab(p)
    p.set_defaults(handler=cmd_camera)

    p = sub.add_parser("recover", help="close a run whose writer died as interrupted")
    p.add_argument("run", metavar="RUN.h5")
    p.add_argument(
        "--lab", metavar="LAB", help="send the interrupted notice as LAB's [notify] says"
    )
    p.set_defaults(handler=cmd_recover)

    p = sub.add_parser("resume", help="continue an interrupted run into the same file")
    p.add_argument("run", metavar="RUN.h5")
    p.add_argument("--lab", metavar="LAB", help="lab file (default: the one the run used)")
    p.set_defaults(handler=cmd_resume)

    p = sub.add_parser("serve", help="a live web page and JSON API of the runs in folders")
    p.add_argument("dirs", nargs="*", metavar="DIR", help="folders of run files (runs)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (127.0.0.1)")
    p.add_argument("--port", type=int, default=8048, help="TCP port (8048; 0: any free one)")
    p.add_argument("--token", metavar="T", help="required on every request; needed beyond loopback")
    p.add_argument(
        "--lab", metavar="LAB", help="send each stalled run's notice as LAB's [notify] says"
    )
    p.set_defaults(handler=cmd_serve)

    p = sub.add_parser(
        "doctor", help="pre-flight check of a rig: stage, camera, output folder (exit 0: ready)"
    )
    _add_lab(p)
    p.add_argument(
        "--protocol",
        metavar="PROTOCOL",
        help="check the free space against this protocol (default: the largest shipped one)",
    )
    p.add_argument("--out", default="runs", metavar="DIR", help="output folder of the runs (runs)")
    p.set_defaults(handler=cmd_doctor)

    p = sub.add_parser("emulate", help="serve an emulated device (c867) on a pty or TCP port")
    p.add_argument("device", choices=["c867"])
    g = p.add_mutually_exclusive_group()
    g.add_argument("--pty", action="store_true", help="serve on a pseudo-terminal (default)")
    g.add_argument("--tcp", type=int, metavar="PORT", help="serve on localhost:PORT (0: any)")
    p.set_defaults(handler=cmd_emulate)
    return parser


def main(argv: Sequence[str] | None = None, out: TextIO | None = None) -> int:
    """Entry point of the ``labctl`` console script; returns the exit code."""
    out = out if out is not None else sys.stdout
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command == "stage" and args.action == "move" and args.angle_deg is None:
        parser.error("stage move needs ANGLE (degrees)")
    handler: Handler = args.handler
    try:
        with _device_claims(args):
            return handler(args, out)
    except UserError as exc:
        print(str(exc), file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:  # Ctrl-C before a command installed its own handling
        print(f"labctl {args.command}: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # The reader went away (``labctl … | head``): stop quietly, and keep Python's
        # final flush of stdout from raising again.
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        return 0
    except Exception as exc:
        # Imported here: the device stack (numpy) is not loaded before a device claim.
        from drivers.errors import DeviceError
        from labctl.store import RunFileError

        if isinstance(exc, DeviceError):
            print(f"labctl {args.command}: {type(exc).__name__}: {exc}", file=sys.stderr)
            return 1
        if not isinstance(exc, RunFileError):
            raise
        print(f"labctl {args.command}: {exc}", file=sys.stderr)
        return 1


def _device_claims(args: argparse.Namespace) -> Any:
    """For commands that use devices: claim those the lab file names, first of all (a
    second process is refused before anything heavy is loaded). ``stage stop`` claims
    nothing here: it asks the owner instead."""
    from contextlib import nullcontext

    from labctl import ownership

    uses_devices = args.command in ("run", "camera") or (
        args.command == "stage" and args.action != "stop"
    )
    if not uses_devices or getattr(args, "sim", False):
        return nullcontext()
    return ownership.early_claims(args.lab, _command_line())
