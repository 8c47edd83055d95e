"""``synthgen aspects``: viewpoint aspects and keypoints of a mesh.

The command line only: the work is done by :mod:`synthgen.labels.aspects`.
"""

from __future__ import annotations

import sys
import warnings

from pathlib import Path
from synthgen.cli.args import OneLineParser, usage_error
from synthgen.labels.aspects import compute_aspects, save_aspect_figure
from synthgen.models import ModelError, UNIT_TO_MM, load_mesh


def main(argv=None) -> int:
    """``synthgen aspects``: compute aspects *and* keypoints of a mesh; writes aspects.json, aspects.png, keypoints.json.

    Usage: ``synthgen aspects --mesh PATH [--out DIR] [--aspects 64] [--theta 0.2] [--views N]
    [--polyhedron icosahedron|hull] [--unit mm]``. ``--out`` defaults to ``<mesh dir>/<stem>_aspects/``;
    ``--unit`` is the unit of the mesh file (converted to mm). The keypoints file holds the thesis
    keypoints per aspect plus fps8, random18 and bbox8 (:func:`synthgen.labels.keypoints.compute_keypoints`).
    Bad input prints one line on stderr and returns 2.

    Example: ``main(["--mesh", "models/obj_000001.ply", "--aspects", "64"])``.
    """
    from synthgen.labels import keypoints as kp

    p = OneLineParser(prog="synthgen aspects", description="Viewpoint aspects and keypoints of a mesh (thesis §4.4-4.5).")
    p.add_argument("--mesh", required=True, help="mesh file (ply, obj, ...)")
    p.add_argument("--out", default=None, help="output folder (default: <mesh dir>/<stem>_aspects)")
    p.add_argument("--aspects", type=int, default=64, help="number of aspect classes (default 64)")
    p.add_argument("--theta", type=float, default=0.2, help="visibility threshold in (0, 1] (default 0.2)")
    p.add_argument("--views", type=int, default=2562, help="number of viewpoints (default 2562)")
    p.add_argument("--polyhedron", choices=("icosahedron", "hull"), default="icosahedron")
    p.add_argument("--unit", choices=tuple(UNIT_TO_MM), default="mm", help="unit of the mesh file (default mm)")
    args = p.parse_or_exit_code(argv, "aspects")
    if isinstance(args, int):
        return args
    mesh_path = Path(args.mesh)
    problems = []
    if not mesh_path.is_file():
        problems.append(f"mesh not found: {mesh_path}")
    if args.aspects < 1:
        problems.append(f"--aspects must be >= 1 (got {args.aspects})")
    if not 0 < args.theta <= 1:
        problems.append(f"--theta must be in (0, 1] (got {args.theta})")
    if args.views < max(1, args.aspects):
        problems.append(f"--views must be >= --aspects (got {args.views})")
    if problems:
        return usage_error("aspects", problems[0])
    try:
        model = load_mesh(mesh_path, args.unit)
    except ModelError as e:  # unreadable or empty mesh
        return usage_error("aspects", f"cannot load {mesh_path}: {e}".replace("\n", " "))
    V, F, colors = model.vertices, model.faces, model.surface_colors()
    out = Path(args.out) if args.out else mesh_path.parent / f"{mesh_path.stem}_aspects"
    out.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        asp = compute_aspects(V, F, n_aspects=args.aspects, theta=args.theta, n_views=args.views, polyhedron=args.polyhedron)
    for w in caught:
        print(f"synthgen aspects: warning: {w.message}", file=sys.stderr)
    asp.to_json(out / "aspects.json")
    save_aspect_figure(asp, None, None, out / "aspects.png")
    data = kp.compute_keypoints(V, F, colors, asp)
    kp.save_keypoints(out / "keypoints.json", data)
    print(f"wrote {out / 'aspects.json'}, {out / 'aspects.png'}, {out / 'keypoints.json'} ({asp.n_aspects} aspects)")
    return 0
