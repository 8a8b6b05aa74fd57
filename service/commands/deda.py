"""`deci deda`: DEDA quality index of a test cloud against a model cloud (docs/method.md §12)."""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from ingest.errors import InputError
from service.commands._common import add_config


def parse_radii(text: str) -> list[float]:
    """``"2"`` or ``"1.5,2,2.5"`` as a list of finite radii > 0; else InputError."""
    out = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        try:
            value = float(part)
        except ValueError:
            raise InputError(f"--radius: {part!r} is not a number (example: --radius 1.5,2,2.5)") from None
        if not math.isfinite(value) or value <= 0:
            raise InputError(f"--radius: {part!r} must be a finite number > 0 (in the clouds' unit)")
        out.append(value)
    if not out:
        raise InputError("--radius needs at least one value (example: --radius 2)")
    return out


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "deda",
        help="DEDA quality index Q of a 3-D scan against its model (PLY, XYZ, CSV)",
        description=(
            "Deviation analysis of two 3-D point clouds by differential entropy (DEDA, the thesis's "
            "section 3.3): prints one JSON object per radius with Q = H_joint - H_sep (0 = the test "
            "matches the model), H_sep, H_joint, n_model and n_test. Both files and the radius are in "
            "one length unit (mm in the thesis). Reads .ply (ASCII or binary), .xyz/.txt/.pts and "
            ".csv (a header naming x,y,z)."
        ),
    )
    add_config(p)  # accepted like every subcommand; DEDA reads no setting
    p.add_argument("model", metavar="MODEL", help="reference cloud (.ply, .xyz, .csv)")
    p.add_argument("test", metavar="TEST", help="cloud to check against it (.ply, .xyz, .csv)")
    p.add_argument("--radius", required=True, metavar="R[,R2,...]",
                   help="search radius, or a comma list such as 1.5,2,2.5,3,3.5")
    p.add_argument("--per-point", metavar="FILE",
                   help="write every joint point with its q_i: .csv, or .ply coloured by q_i; with several "
                   "radii one file per radius, FILE's name with _r<radius> added")
    p.add_argument("--png", metavar="FILE",
                   help="draw the test cloud coloured by q_i from three views (one file per radius as above)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar or progress log lines")
    p.set_defaults(func=run)


def per_radius(path: str, radius: float, several: bool) -> Path:
    """``path`` itself, or with ``_r<radius>`` before its suffix when several radii are swept."""
    p = Path(path)
    return p.with_name(f"{p.stem}_r{radius:g}{p.suffix}") if several else p


def run(args: argparse.Namespace) -> int:
    from service.deda import deviation_sweep
    from service.deda_io import read_cloud
    from service.progress import Progress

    if getattr(args, "config", None):  # DEDA reads no setting, but a --config given must still be a valid one
        from service.commands._common import load

        load(args)
    radii = parse_radii(args.radius)
    if args.per_point and Path(args.per_point).suffix.lower() not in (".csv", ".ply"):
        raise InputError(f"--per-point {args.per_point}: use a .csv or .ply file name")
    if args.png and Path(args.png).suffix.lower() != ".png":
        raise InputError(f"--png {args.png}: use a .png file name")
    for option, value in (("--per-point", args.per_point), ("--png", args.png)):
        if value:
            _check_writable(option, Path(value))
    model = read_cloud(args.model)
    test = read_cloud(args.test)
    total = len(radii) * (model.shape[0] + test.shape[0])  # joint points: at most this many
    with Progress(total, unit="point", desc="deda", enabled=not args.no_progress) as progress:
        results = deviation_sweep(model, test, radii, progress=progress.update)
        progress.update(max(0, total - progress.done))  # duplicates make the joint cloud smaller
    several = len(radii) > 1
    for res in results:
        sys.stdout.write(json.dumps(res.summary()) + "\n")
        if args.per_point:
            _write_per_point(per_radius(args.per_point, res.radius, several), res)
        if args.png:
            from service.deda_plot import draw

            draw(per_radius(args.png, res.radius, several), test, res.q_test,
                 title=f"{Path(args.test).name} against {Path(args.model).name}: r = {res.radius:g}, "
                 f"Q = {res.Q:.4g}")
    sys.stdout.flush()
    return 0


def _check_writable(option: str, path: Path) -> None:
    """Refuse an output file whose folder cannot hold it, before any computing."""
    folder = path.parent
    if folder.exists() and not folder.is_dir():
        raise InputError(f"{option} {path}: {folder} is a file, not a folder; give a file name in a folder")
    if not folder.exists():
        raise InputError(f"{option} {path}: the folder {folder} does not exist; create it or give another path")
    if path.is_dir():
        raise InputError(f"{option} {path}: is a folder; give a file name")


def _write_per_point(path: Path, res) -> None:
    from service.deda_io import write_per_point
    from service.deda_plot import q_colours

    columns = {
        "origin": res.origin, "k": res.neighbours_joint,
        "h_joint": res.entropy_joint, "h_own": res.entropy_own, "q": res.q,
    }
    colour = q_colours(res.q) if path.suffix.lower() == ".ply" else None
    write_per_point(path, res.points, columns, colour)
