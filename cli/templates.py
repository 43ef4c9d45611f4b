"""``refpose templates``: prebuild the template cache of a mesh."""

from __future__ import annotations

import click

from .options import fail_on_input_error


@click.command("templates")
@click.argument("mesh", type=click.Path(dir_okay=False))
@click.option("--out", "cache_dir", type=click.Path(file_okay=False), default=None,
              help="Cache folder (default: ~/.cache/refpose-cv/templates).")
@click.option("--mesh-units", type=click.Choice(["mm", "cm", "m"]), default="mm", show_default=True)
@click.option("--templates", "n_templates", type=click.IntRange(8, 2048), default=128, show_default=True,
              help="Number of templates N.")
@click.option("--selector", type=click.Choice(["classical", "onnx"]), default="classical", show_default=True)
@click.option("--preview", type=click.Path(dir_okay=False), default=None, help="Write a montage PNG of the templates.")
@fail_on_input_error
def templates(mesh, cache_dir, mesh_units, n_templates, selector, preview):
    """Render the N templates of MESH and store them in the cache (used by later runs)."""
    import time

    from refpose_cv.config import TemplateParams
    from refpose_cv.mesh import load_mesh
    from refpose_cv.render import Renderer
    from refpose_cv.selection import make_selector
    from refpose_cv.templates import build_template_bank, default_cache_dir

    t0 = time.perf_counter()
    m = load_mesh(mesh, units=mesh_units, argname="MESH")
    t_load = time.perf_counter() - t0
    with Renderer() as r:
        bank = build_template_bank(m, r, make_selector(selector), TemplateParams(n_templates=n_templates),
                                   cache_dir=cache_dir)
        if preview:
            from refpose_cv.atomic import write_image_atomic
            from refpose_cv.viz import montage

            tiles = [bank.render(r, m, i).rgb for i in range(0, bank.n, max(1, bank.n // 32))]
            write_image_atomic(preview, montage(tiles, columns=8, tile_width=128))
    where = cache_dir or default_cache_dir()
    state = "already cached" if bank.from_cache else f"built in {bank.build_seconds:.2f} s"
    click.echo(f"{m.name}: {bank.n} templates {state} (mesh read in {t_load:.2f} s, diameter {m.diameter:.1f} mm) -> {where}")
