"""``refpose templates``: prebuild the template cache of a mesh."""

from __future__ import annotations

import click

from .options import (
    check_output_dir, fail_on_input_error, mesh_units_option, output_dir_option, output_file_option,
    selector_option, templates_option,
)


@click.command("templates")
@click.argument("mesh", type=click.Path(dir_okay=False))
@output_dir_option("--out", "cache_dir", default=None, help="Cache folder (default: ~/.cache/refpose-cv/templates).")
@mesh_units_option()
@templates_option(help="Number of templates N (default: the estimator's, as `demo` and `estimate` read them).")
@selector_option(help="Template selector whose features are cached (default: the estimator's).")
@output_file_option("--preview", default=None, help="Write a montage PNG of the templates.")
@fail_on_input_error
def templates(mesh, cache_dir, mesh_units, n_templates, selector, preview):
    """Render the N templates of MESH and store them, with their keypoints, in the cache (used by later runs).

    With the default options the cache holds what `estimate`, `demo` and `bop estimate` read on first use.
    Exits with an error when the cache folder cannot be written, checked before rendering.
    """
    import time
    from pathlib import Path

    from refpose_cv.estimator import PoseEstimator
    from refpose_cv.mesh import load_mesh
    from refpose_cv.templates import default_cache_dir

    from .options import make_config

    config = make_config(selector=selector, n_templates=n_templates)  # fail before rendering

    where = Path(cache_dir) if cache_dir else default_cache_dir()
    if cache_dir is None:
        check_output_dir(where, "--out")  # the default cache, not checked by the option
    t0 = time.perf_counter()
    m = load_mesh(mesh, units=mesh_units, argname="MESH")
    t_load = time.perf_counter() - t0
    before = _cache_files(where, m.name)
    with PoseEstimator(m, config=config, cache_dir=where) as est:
        r = est.renderer
        bank = est.prepare()
        if not bank.from_cache and _cache_files(where, m.name) == before:
            raise click.ClickException(f"the templates of {m.name} were built but could not be written to the "
                                       f"cache folder {where} (see the warning above)")
        if preview:
            from refpose_cv.atomic import write_image_atomic
            from refpose_cv.viz import montage

            tiles = [bank.render(r, m, i).rgb for i in range(0, bank.n, max(1, bank.n // 32))]
            write_image_atomic(preview, montage(tiles, columns=8, tile_width=128))
    state = "already cached" if bank.from_cache else f"built in {bank.build_seconds:.2f} s"
    click.echo(f"{m.name}: {bank.n} templates {state} (mesh read in {t_load:.2f} s, diameter {m.diameter:.1f} mm) -> {where}")


def _cache_files(folder, mesh_name: str) -> dict:
    """``{file name: (mtime_ns, size)}`` of the cached banks of ``mesh_name`` in ``folder`` (not their keypoints)."""
    if not folder.is_dir():
        return {}
    prefix = f"{mesh_name}-"
    return {p.name: (p.stat().st_mtime_ns, p.stat().st_size) for p in folder.iterdir()
            if p.name.startswith(prefix) and p.suffix == ".npz" and not p.name.startswith(f"{prefix}kp-")}
