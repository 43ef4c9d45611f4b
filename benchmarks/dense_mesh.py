"""Load a dense mesh and build its template bank: wall time, CPU time and peak RSS (issue 8, item 8).

    python benchmarks/dense_mesh.py [--subdivisions 8] [--out /tmp/dense]

Writes an icosphere (subdivisions 8: 1,310,720 faces, every vertex on the convex hull, the diameter's worst
case) as PLY, then, in a fresh process, loads it with ``load_mesh`` and builds the N = 128 template bank without
the cache, and prints one line of measurements.
"""

from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import time
from pathlib import Path


def _child(path: str) -> None:
    from refpose_cv import PoseEstimator
    from refpose_cv.mesh import load_mesh

    t0, c0 = time.perf_counter(), time.process_time()
    mesh = load_mesh(path)
    t1 = time.perf_counter()
    with PoseEstimator(mesh, use_cache=False) as est:
        bank = est.template_bank()
        rendered = est.mesh()
    t2, c2 = time.perf_counter(), time.process_time()
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"faces {len(mesh.faces)}, rendered from {len(rendered.faces)} faces, diameter {mesh.diameter:.3f} mm, "
          f"load {t1 - t0:.1f} s, bank of {bank.n} templates {t2 - t1:.1f} s, total {t2 - t0:.1f} s wall, "
          f"{c2 - c0:.1f} s CPU, peak RSS {peak_mib:.0f} MiB")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--subdivisions", type=int, default=8)
    ap.add_argument("--out", default="/tmp/refpose-dense")
    ap.add_argument("--child", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        _child(args.child)
        return
    import trimesh

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"icosphere{args.subdivisions}.ply"
    if not path.is_file():
        trimesh.creation.icosphere(subdivisions=args.subdivisions, radius=50.0).export(path)
    subprocess.run([sys.executable, __file__, "--child", str(path)], check=True)


if __name__ == "__main__":
    main()
