"""Benchmark aspect construction on a ~100k-face mesh with 5k viewpoints, both delegate polyhedra.

Run: ``python bench/bench_aspects.py [--views 5000] [--mesh torus|bumpy|sphere] [--repeat 3] [--threads N] [--keypoints]``.

* ``torus``: 100,000 faces (500 x 100 sections), concave (the hull bridges the hole), watertight.
* ``bumpy``: icosphere (81,920 faces) with 2 % radial vertex noise: the hard case for the hull
  variant (most hull vertices are not flush with the mesh, so many rays graze the surface and are cast).
* ``sphere``: the same icosphere without noise (every hull ray is decided without casting; the
  largest bit tables).

Prints seconds per stage: visibility sets (the hull's includes building the hull), merging
(group_aspects), and compute_aspects in total; the hull pass also as CPU seconds of this process,
the steadier figure on a shared machine, split by step (summed over the threads the views are split
over, ``--threads``, default: the CPUs available): the hull (qhull), the front-face test, the exact
solid shortcuts, the segments cast with Embree and the bit-packed (views x faces) output table, as
``compute_aspects`` uses it (``packed=True``).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import trimesh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from synthgen.labels import aspects as A  # noqa: E402


def make_mesh(name: str) -> trimesh.Trimesh:
    if name == "torus":
        return trimesh.creation.torus(100.0, 35.0, major_sections=500, minor_sections=100)
    m = trimesh.creation.icosphere(6, radius=100.0)
    if name == "bumpy":
        rng = np.random.default_rng(0)
        m.vertices *= (1 + 0.02 * rng.random(len(m.vertices)))[:, None]
    return m


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--views", type=int, default=5000)
    p.add_argument("--mesh", choices=("torus", "bumpy", "sphere"), action="append")
    p.add_argument("--aspects", type=int, default=64)
    p.add_argument("--keypoints", action="store_true", help="also time thesis keypoints of all aspects (icosahedron)")
    p.add_argument("--repeat", type=int, default=1, help="hull passes per mesh; the one of median CPU time is printed")
    p.add_argument("--threads", type=int, default=None, help="threads of the hull pass (default: the CPUs available, at most 4)")
    a = p.parse_args(argv)
    meshes = a.mesh or ["torus"]
    D = A.view_directions(a.views)
    for name in meshes:
        m = make_mesh(name)
        V, F = np.asarray(m.vertices), np.asarray(m.faces)
        print(f"mesh {name}: {len(F)} faces, {len(V)} vertices; {a.views} viewpoints, {a.aspects} aspects")

        t0 = time.perf_counter()
        P, PF = A.enclosing_icosahedron(V)
        vis = A.visibility_sets(P, PF, D, theta=0.2, center=np.zeros(3))
        t1 = time.perf_counter()
        A.group_aspects(vis, D, n_aspects=a.aspects)
        t2 = time.perf_counter()
        print(f"  icosahedron: visibility {t1 - t0:7.2f} s  merge {t2 - t1:6.2f} s  ({len(np.unique(vis, axis=0))} distinct sets)")

        runs = []
        for _ in range(a.repeat):
            stages: dict = {}
            t0, c0 = time.perf_counter(), time.process_time()
            vis, HV, HF = A.hull_visibility_sets(V, F, D, return_hull=True, stages=stages, packed=True, threads=a.threads)
            runs.append((time.process_time() - c0, time.perf_counter() - t0, stages))
        cpu, wall, stages = sorted(runs, key=lambda r: r[0])[len(runs) // 2]  # the run of median CPU time
        threads = A._default_threads() if a.threads is None else a.threads
        t1 = time.perf_counter()
        A.group_aspects(vis, D, n_aspects=a.aspects)
        t2 = time.perf_counter()
        split = "  ".join(f"{k} {stages[k]:.2f}" for k in ("hull", "front", "solid", "cast", "table"))
        print(
            f"  hull ({len(HF)} faces): visibility {wall:7.2f} s (cpu {cpu:.2f} s; median of {len(runs)}; {threads} threads)  merge {t2 - t1:6.2f} s"
            f"  ({len({row.tobytes() for row in vis.bits})} distinct sets)\n    cpu s by step: {split}; {stages['rays']} segments cast"
        )

        t0 = time.perf_counter()
        asp = A.compute_aspects(V, F, n_aspects=a.aspects, n_views=a.views, polyhedron="icosahedron")
        t1 = time.perf_counter()
        print(f"  compute_aspects(icosahedron) total {t1 - t0:7.2f} s")
        if a.keypoints:
            from synthgen.labels import keypoints as KP

            t0 = time.perf_counter()
            KP.compute_keypoints(V, F, None, asp)
            print(f"  compute_keypoints ({asp.n_aspects} aspects) {time.perf_counter() - t0:7.2f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
