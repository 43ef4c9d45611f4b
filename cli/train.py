"""``refpose train``: train the learned networks (needs the ``train`` extra: torch, pybullet, onnx)."""

from __future__ import annotations

import functools
import json
import shutil
import time
from pathlib import Path

import click

from .options import fail_on_input_error


@click.group("train")
def train() -> None:
    """Train the networks shipped in models_onnx/ (extra 'train')."""


@train.command("classifier")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Run folder: pairs.npz, checkpoint.pt, best.pt, template_classifier.onnx, summary.json.")
@click.option("--pairs", type=click.IntRange(min=10), default=None,
              help="Approximate number of labelled (query, template) pairs [default: 13000].")
@click.option("--epochs", type=click.IntRange(min=1), default=None, help="Training epochs [default: 6].")
@click.option("--smoke", is_flag=True, help="Tiny data (2 procedural objects, 16 templates) and 1 epoch: seconds.")
@click.option("--resume", is_flag=True, help="Continue from OUT/checkpoint.pt (same options).")
@click.option("--seed", type=int, default=0, show_default=True, help="Objects, renders and training.")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True,
              help="Processes rendering and labelling pairs.")
@click.option("--threads", type=click.IntRange(min=1), default=2, show_default=True, help="Torch CPU threads.")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option("--install", is_flag=True, help="Also copy the ONNX file to models_onnx/template_classifier.onnx.")
@fail_on_input_error
def classifier(out_dir, pairs, epochs, smoke, resume, seed, workers, threads, device, install):
    """Generate labelled pairs, train the template classifier, export OUT/template_classifier.onnx."""
    try:
        from refpose_cv.training.export import export_onnx
        from refpose_cv.training.recipe import ClassifierRecipe, prepare_pairs, smoke_recipe
        from refpose_cv.training.train import train_classifier
    except ModuleNotFoundError as exc:
        raise click.ClickException(f"{exc.name} is missing: pip install 'refpose-cv[train]'") from exc
    import dataclasses

    recipe = smoke_recipe(seed) if smoke else ClassifierRecipe(seed=seed)
    changes = {k: v for k, v in dict(pairs=pairs, epochs=epochs).items() if v is not None}
    recipe = dataclasses.replace(recipe, **changes)
    t0 = time.perf_counter()
    pairs_path = prepare_pairs(out_dir, recipe, workers=workers,
                               progress=lambda d, n, s: click.echo(f"pairs: object {d}/{n} ({s:.1f} s)", err=True))
    t_data = time.perf_counter() - t0
    summary = train_classifier(pairs_path, out_dir, recipe, resume=resume, threads=threads,
                               device=None if device == "auto" else device,
                               on_epoch=lambda e, r: click.echo(
                                   f"epoch {e}: train loss {r['train_loss']:.4f}, val AUC {r['val']['auc']:.3f}", err=True))
    onnx_path = export_onnx(out_dir / "best.pt", out_dir / "template_classifier.onnx",
                            input_size=recipe.pair.input_size,
                            metadata={"recipe": recipe.to_json(), "hardware": summary["hardware"],
                                      "train_seconds": f"{summary['seconds']:.0f}"})
    summary.update(data_seconds=t_data, recipe=json.loads(recipe.to_json()), onnx=str(onnx_path))
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    if install:
        from models_onnx import model_path

        shutil.copyfile(onnx_path, model_path("template_classifier.onnx"))
    click.echo(f"trained on {summary['n_train_pairs']} pairs in {summary['seconds']:.0f} s ({summary['hardware']}), "
               f"data {t_data:.0f} s, best val AUC {summary['best_val_auc']:.3f} -> {onnx_path}")


@train.command("refiner")
@click.option("--net", type=click.Choice(["geometry", "relpose"]), required=True,
              help="The geometry estimation network or the relative-pose network.")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Run folder: refine_pairs.npz, checkpoint.pt, NET.onnx, summary.json.")
@click.option("--pairs", "pairs_path", type=click.Path(dir_okay=False, path_type=Path), multiple=True,
              help="Use this refine_pairs.npz instead of generating OUT/refine_pairs.npz. Repeat it to train on "
                   "the union; the validation pairs are then the first file's.")
@click.option("--ablation", type=click.Choice(["none", "no_pe", "bilinear", "no_cg"]), default="none",
              show_default=True, help="Geometry-network ablation (paper Table 5).")
@click.option("--steps", type=click.IntRange(min=1), default=None, help="Optimiser steps [default: 1500].")
@click.option("--batch-size", type=click.IntRange(min=1), default=None, help="Pairs per step [default: 24].")
@click.option("--max-minutes", type=click.FloatRange(min=0.01), default=None,
              help="Stop after this wall-clock time (the checkpoint and summary say how many steps ran).")
@click.option("--smoke", is_flag=True, help="2 procedural objects, 8 pairs, 2 steps: seconds.")
@click.option("--resume", is_flag=True, help="Continue from OUT/checkpoint.pt (same options).")
@click.option("--seed", type=int, default=0, show_default=True, help="Objects, renders and training.")
@click.option("--workers", type=click.IntRange(min=1), default=1, show_default=True, help="Processes rendering pairs.")
@click.option("--threads", type=click.IntRange(min=1), default=2, show_default=True, help="Torch CPU threads.")
@click.option("--warp", is_flag=True, help="Geometry network: predict a flow warping G_r^pos, with flow supervision.")
@click.option("--lr", type=click.FloatRange(min=0, min_open=True), default=None,
              help="AdamW learning rate [default: 2e-3 geometry, 5e-4 relpose].")
@click.option("--install", is_flag=True, help="Also copy the ONNX file into models_onnx/ (geometry_net.onnx, "
                                               "geometry_net_warp.onnx, relpose_net.onnx, or "
                                               "geometry_net_ABLATION.onnx).")
@fail_on_input_error
def refiner(net, out_dir, pairs_path, ablation, steps, batch_size, max_minutes, smoke, resume, seed, workers,
            threads, warp, lr, install):
    """Render refinement pairs, train one network of the learned refiner, export OUT/NET.onnx."""
    try:
        from refpose_cv.training.refine_data import RefinePairConfig, prepare_refine_pairs, smoke_pair_config
        from refpose_cv.training.refiner_train import RefinerRecipe, export_refiner_onnx, train_refiner_net
    except ModuleNotFoundError as exc:
        raise click.ClickException(f"{exc.name} is missing: pip install 'refpose-cv[train]'") from exc
    import dataclasses

    recipe = RefinerRecipe(net=net, ablation=ablation, seed=seed, warp=warp and net == "geometry", lr=lr)
    if smoke:
        recipe = dataclasses.replace(recipe, steps=2, batch_size=4, checkpoint_every=1)
    changes = {k: v for k, v in dict(steps=steps, batch_size=batch_size).items() if v is not None}
    recipe = dataclasses.replace(recipe, **changes)
    t0 = time.perf_counter()
    pairs_path = list(pairs_path) or None
    if pairs_path is None:
        cfg = smoke_pair_config(seed) if smoke else RefinePairConfig(seed=seed)
        pairs_path = prepare_refine_pairs(out_dir, cfg, workers=workers,
                                          on_object=lambda d, n: click.echo(f"pairs: object {d}/{n}", err=True))
    t_data = time.perf_counter() - t0
    summary = train_refiner_net(pairs_path, out_dir, recipe, resume=resume, threads=threads,
                                max_seconds=None if max_minutes is None else 60.0 * max_minutes,
                                on_log=lambda s, loss: click.echo(f"step {s}: loss {loss:.4f}", err=True))
    variant = "warp" if recipe.warp and ablation == "none" else ("none" if ablation == "none" else
                                                                 ablation + ("_warp" if recipe.warp else ""))
    name = "relpose_net" if net == "relpose" else ("geometry_net" if variant == "none" else f"geometry_net_{variant}")
    onnx_path, err = export_refiner_onnx(out_dir / "checkpoint.pt", out_dir / f"{name}.onnx",
                                         metadata={"hardware": summary["hardware"],
                                                   "train_seconds": f"{summary['seconds']:.0f}",
                                                   "steps": str(summary["steps"])})
    summary.update(data_seconds=t_data, onnx=str(onnx_path), onnx_max_abs_diff=err,
                   pairs=[str(p) for p in pairs_path] if isinstance(pairs_path, list) else str(pairs_path))
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    if install:
        from models_onnx import model_path

        shutil.copyfile(onnx_path, model_path(f"{name}.onnx"))
    click.echo(f"{name}: {summary['steps']} steps in {summary['seconds']:.0f} s ({summary['hardware']}), "
               f"val {json.dumps({k: round(v, 4) for k, v in summary['val'].items()})}, "
               f"|onnx - torch| {err:.1e} -> {onnx_path}")


def _head_run_options(data_name: str, onnx_name: str, *, smoke: str, init: str, extra: str):
    """The options ``train head`` and ``train verifier`` share (the same recipe, data and export steps)."""
    options = [
        click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), required=True,
                     help=f"Run folder: {data_name} (+ .parts/), checkpoint.pt, best.pt, {onnx_name}, summary.json."),
        click.option("--queries-per-object", type=click.IntRange(min=1), default=None,
                     help="Rendered queries per training object [default: 40]."),
        click.option("--epochs", type=click.IntRange(min=1), default=None, help="Training epochs [default: 15]."),
        click.option("--max-data-minutes", type=click.FloatRange(min=0.0), default=None,
                     help="Start no new object's queries after this wall time (the rest: a later run)."),
        click.option("--objects", "max_objects", type=click.IntRange(min=1), default=None,
                     help="Use the first N training objects only [default: all 74]."),
        click.option("--max-minutes", type=click.FloatRange(min=0.01), default=None,
                     help="Stop training after this wall time [default: 60]."),
        click.option("--smoke", is_flag=True, help=smoke),
        click.option("--resume", is_flag=True, help=f"Continue training from OUT/checkpoint.pt (same options); the "
                                                    f"data always continues from OUT/{data_name}.parts/."),
        click.option("--seed", type=int, default=0, show_default=True, help="Objects, renders and training."),
        click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True,
                     help="Torch and onnxruntime CPU threads."),
        click.option("--init", "init", type=click.Path(exists=True, dir_okay=False, path_type=Path), default=None,
                     help=f"Start a fresh run from this checkpoint's weights (e.g. {init}), or from an exported "
                          f".onnx file's (e.g. models_onnx/selection_head_v2.onnx)."),
        click.option("--install", is_flag=True, help=f"Also copy the ONNX file to models_onnx/{onnx_name}."),
        click.option("--extra-data", "extra_data", multiple=True,
                     type=click.Path(exists=True, dir_okay=False, path_type=Path),
                     help=f"Also train on this {data_name} of the same object list (e.g. {extra}; repeatable)."),
    ]

    def apply(command):
        for option in reversed(options):
            command = option(command)
        return command

    return apply


@train.command("head")
@_head_run_options("head_data.npz", "selection_head.onnx",
                   smoke="2 procedural objects, 3 queries each, 16 templates, 1 epoch: seconds.",
                   init="the first head's best.pt", extra="the first head's")
@click.option("--hard", is_flag=True, help="Harder queries, closer to real photographs (the second head's data, "
                                           "refpose_cv.training.head_data.HARD_QUERIES): small objects, meshes as "
                                           "clutter and occluders, light, lower resolution, JPEG.")
@click.option("--top-k", "top_k", type=click.IntRange(min=1), default=None,
              help="Training-free top pairs kept per query [default: 32].")
@click.option("--far-pairs", "far_pairs", type=click.IntRange(min=0), default=0, show_default=True,
              help="Random pairs from outside the top-k added per query as far negatives.")
@click.option("--encoder-output", "encoder_output", type=click.Choice(["feat16", "both"]), default="feat16",
              show_default=True, help="The training-free order whose top-k pairs are kept: the stride-16 similarity "
                                      "(the earlier heads' data) or the stride-8 + stride-16 one (the estimator's "
                                      "default encoder_output).")
@click.option("--box-mask", "box_mask", type=click.Choice(["grabcut", "learned_grabcut"]), default="grabcut",
              show_default=True, help="Mask estimate of the box-only queries (learned_grabcut: the estimator's "
                                      "default box_mask).")
@click.option("--render-seed", "render_seed", type=int, default=None,
              help="Seed of the renders only (other queries of the same objects, split and training unchanged) "
                   "[default: --seed; 1 with --hard].")
@click.option("--n-templates", "n_templates", type=click.IntRange(min=1), default=None,
              help="Templates per object of the pools the pairs come from [default: 128, the earlier heads' data; "
                   "16 with --smoke]; 192 is the estimator's n_templates since the twelfth session.")
@click.option("--encoder-model", "encoder_model", default="appearance_encoder.onnx", show_default=True,
              help="The frozen encoder of the pools and the head's inputs (as EstimatorConfig.encoder_model): a "
                   "shipped file name of models_onnx/ (e.g. appearance_encoder_lite0.onnx) or a path. The exported "
                   "head records it; run it with the same encoder_model.")
@fail_on_input_error
def head(out_dir, queries_per_object, epochs, max_data_minutes, max_objects, max_minutes, smoke, resume, seed, threads,
         init, install, extra_data, hard, top_k, far_pairs, encoder_output, box_mask, render_seed, n_templates,
         encoder_model):
    """Render queries, run the frozen encoder once, train the selection head, export OUT/selection_head.onnx."""
    try:
        from refpose_cv.training.head_data import HARD_QUERIES, HeadDataConfig, generate_head_data
        from refpose_cv.training.head_train import HeadRecipe, export_head_onnx, train_head
    except ModuleNotFoundError as exc:
        raise click.ClickException(f"{exc.name} is missing: pip install 'refpose-cv[train]'") from exc
    import dataclasses

    from refpose_cv.selection.encoder_head import encoder_metadata

    data_cfg = HeadDataConfig(seed=seed, encoder_output=encoder_output, box_mask=box_mask, encoder_model=encoder_model,
                              **(HARD_QUERIES if hard else {}))
    if smoke:
        data_cfg = dataclasses.replace(data_cfg, n_objects_procedural=2, n_objects_urdf=0, everyday=False,
                                       queries_per_object=3, n_templates=16, top_k=8)
    if queries_per_object is not None:
        data_cfg = dataclasses.replace(data_cfg, queries_per_object=queries_per_object)
    if n_templates is not None:
        data_cfg = dataclasses.replace(data_cfg, n_templates=n_templates)
    if top_k is not None or far_pairs:
        data_cfg = dataclasses.replace(data_cfg, top_k=data_cfg.top_k if top_k is None else top_k, far_pairs=far_pairs)
    if render_seed is not None:
        data_cfg = dataclasses.replace(data_cfg, render_seed=render_seed)
    recipe = _head_recipe(HeadRecipe(seed=seed), smoke, epochs, max_minutes)
    data_path, t_data = _head_data(generate_head_data, out_dir / "head_data.npz", data_cfg, threads,
                                   max_data_minutes, max_objects)
    summary = train_head([data_path, *extra_data], out_dir, recipe, resume=resume, threads=threads, init=init,
                         on_epoch=lambda e, h: click.echo(
                             f"epoch {e}: loss {h['train_loss']:.4f}, val hit@1 {h['val']['head_hit@1']:.3f} "
                             f"(training-free {h['val']['base_hit@1']:.3f}), hit@4 {h['val']['head_hit@4']:.3f} "
                             f"({h['val']['base_hit@4']:.3f})", err=True))
    summary.update(init=None if init is None else str(init), extra_data=[str(p) for p in extra_data])
    onnx_path, err = _export_head_run(export_head_onnx, out_dir, "selection_head.onnx", summary, data_cfg, t_data,
                                      metadata=encoder_metadata(data_cfg.encoder_model), install=install)
    click.echo(f"selection head: {summary['epochs']} epochs in {summary['seconds']:.0f} s ({summary['hardware']}) on "
               f"{summary['n_train_queries']} queries, data {t_data:.0f} s, best val {json.dumps(summary['best_val'])}, "
               f"|onnx - torch| {err:.1e} -> {onnx_path}")


@train.command("verifier")
@_head_run_options("verifier_data.npz", "verifier.onnx", smoke="2 procedural objects, 3 queries each, 1 epoch: seconds.",
                   init="the selection head's best.pt", extra="the first verifier's")
@click.option("--pipeline", is_flag=True, help="Hypotheses from the real pipeline (verifier v2's data, "
                                               "hypothesis_source='pipeline'): each query, half photo-like, is "
                                               "estimated and its hypotheses, flip candidates and final pose kept.")
@click.option("--name", "onnx_name", default="verifier.onnx", show_default=True,
              help="File name of the exported network (and of --install's copy), e.g. verifier_v2.onnx.")
@fail_on_input_error
def verifier(out_dir, queries_per_object, epochs, max_data_minutes, max_objects, max_minutes, smoke, resume, seed,
             threads, init, install, extra_data, pipeline, onnx_name):
    """Render queries with hypotheses near the truth, flipped and far off (or, with --pipeline, the pipeline's
    own), run the frozen encoder once, train the verifier (the selection head's network on renders at the
    hypotheses), export OUT/verifier.onnx."""
    try:
        from refpose_cv.training.head_data import generate_head_data
        from refpose_cv.training.head_train import HeadRecipe, export_head_onnx, train_head
        from refpose_cv.training.verifier_data import VerifierDataConfig, make_verifier_queries
    except ModuleNotFoundError as exc:
        raise click.ClickException(f"{exc.name} is missing: pip install 'refpose-cv[train]'") from exc
    import dataclasses

    data_cfg = VerifierDataConfig(seed=seed, hypothesis_source="pipeline" if pipeline else "synthetic")
    if smoke:
        data_cfg = dataclasses.replace(data_cfg, n_objects_procedural=2, n_objects_urdf=0, everyday=False,
                                       queries_per_object=3)
    if queries_per_object is not None:
        data_cfg = dataclasses.replace(data_cfg, queries_per_object=queries_per_object)
    recipe = _head_recipe(HeadRecipe(seed=seed), smoke, epochs, max_minutes)
    data_path, t_data = _head_data(functools.partial(generate_head_data, make_queries=make_verifier_queries),
                                   out_dir / "verifier_data.npz", data_cfg, threads, max_data_minutes, max_objects)
    summary = train_head([data_path, *extra_data], out_dir, recipe, resume=resume, threads=threads, init=init,
                         on_epoch=lambda e, h: click.echo(
                             f"epoch {e}: loss {h['train_loss']:.4f}, val hit@1 {h['val']['head_hit@1']:.3f} "
                             f"(random order {h['val']['base_hit@1']:.3f})", err=True))
    summary.update(init=None if init is None else str(init), extra_data=[str(p) for p in extra_data])
    onnx_path, err = _export_head_run(export_head_onnx, out_dir, onnx_name, summary, data_cfg, t_data,
                                      metadata={"model": "verifier",
                                                "input_builder": "refpose_cv.verifier.verifier_inputs"},
                                      install=install)
    click.echo(f"verifier: {summary['epochs']} epochs in {summary['seconds']:.0f} s ({summary['hardware']}) on "
               f"{summary['n_train_queries']} queries, data {t_data:.0f} s, best val {json.dumps(summary['best_val'])}, "
               f"|onnx - torch| {err:.1e} -> {onnx_path}")


def _head_recipe(recipe, smoke: bool, epochs, max_minutes):
    """The head trainer's recipe (selection head and verifier) with the command's --smoke, --epochs, --max-minutes."""
    import dataclasses

    if smoke:
        recipe = dataclasses.replace(recipe, epochs=1, val_fraction=0.5)
    changes = {k: v for k, v in dict(epochs=epochs, max_seconds=None if max_minutes is None else 60.0 * max_minutes)
               .items() if v is not None}
    return dataclasses.replace(recipe, **changes)


def _head_data(generate, path: Path, data_cfg, threads: int, max_data_minutes, max_objects) -> tuple:
    """(data path, seconds): ``generate`` (``generate_head_data`` or a partial of it) run into ``path``, resumable."""
    path.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    data_path = generate(path, data_cfg, threads=threads,
                         max_seconds=None if max_data_minutes is None else 60.0 * max_data_minutes,
                         max_objects=max_objects,
                         on_object=lambda d, n, s: click.echo(f"queries: object {d}/{n} ({s:.1f} s)", err=True))
    return data_path, time.perf_counter() - t0


def _export_head_run(export, out_dir: Path, onnx_name: str, summary: dict, data_cfg, t_data: float, *,
                     metadata: dict, install: bool) -> tuple:
    """Export OUT/best.pt to OUT/``onnx_name`` with the run's metadata, write OUT/summary.json, copy the file
    into models_onnx/ with ``install``. Returns (onnx path, |onnx - torch|)."""
    import dataclasses

    data = dataclasses.asdict(data_cfg)
    onnx_path, err = export(out_dir / "best.pt", out_dir / onnx_name,
                            metadata={**metadata, "hardware": summary["hardware"],
                                      "train_seconds": f"{summary['seconds']:.0f}", "data": json.dumps(data)})
    summary.update(data_seconds=t_data, data=data, onnx=str(onnx_path), onnx_max_abs_diff=err)
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    if install:
        from models_onnx import model_path

        shutil.copyfile(onnx_path, model_path(onnx_name))
    return onnx_path, err


@train.command("segmenter")
@click.option("--out", "out_dir", type=click.Path(file_okay=False, path_type=Path), required=True,
              help="Run folder: seg_data.npz (+ .parts/), best.pt, box_segmenter.onnx, summary.json.")
@click.option("--queries-per-object", type=click.IntRange(min=1), default=None,
              help="Rendered queries per training object [default: 60; 96 with --hard].")
@click.option("--objects", "max_objects", type=click.IntRange(min=2), default=None,
              help="Use the first N training objects only [default: all 74].")
@click.option("--max-data-minutes", type=click.FloatRange(min=0.0), default=None,
              help="Start no new object's queries after this wall time (the rest: a later run, same OUT).")
@click.option("--max-minutes", type=click.FloatRange(min=0.01), default=None,
              help="Stop training after this wall time [default: 15].")
@click.option("--steps", type=click.IntRange(min=1), default=None, help="Optimiser steps [default: 6000].")
@click.option("--smoke", is_flag=True, help="2 procedural objects, 4 crops each, 4 steps: seconds.")
@click.option("--seed", type=int, default=0, show_default=True, help="Objects, renders and training.")
@click.option("--threads", type=click.IntRange(min=1), default=1, show_default=True,
              help="Torch and onnxruntime CPU threads.")
@click.option("--hard", is_flag=True, help="The v2 data (V2_DATA): clutter in the object's own look and a twin, "
              "more and larger occluders, loose boxes, two crops per render.")
@click.option("--name", "onnx_name", default="box_segmenter.onnx", show_default=True,
              help="File name of the ONNX output (in OUT and, with --install, in models_onnx/).")
@click.option("--extra-data", "extra_data", multiple=True,
              type=click.Path(exists=True, dir_okay=False, path_type=Path), help="Also train on this seg_data.npz of the same object list (e.g. another run's; repeatable).")
@click.option("--install", is_flag=True, help="Also copy the ONNX file to models_onnx/ (--name).")
@fail_on_input_error
def segmenter(out_dir, queries_per_object, max_objects, max_data_minutes, max_minutes, steps, smoke, seed, threads,
              hard, onnx_name, extra_data, install):
    """Render box crops of the training objects with their visible masks, run the frozen encoder once, train the
    box segmenter's decoder (box_mask="learned"), export OUT/NAME (box_segmenter.onnx)."""
    try:
        from refpose_cv.training.data import object_set
        from refpose_cv.training.seg_data import V2_DATA, SegDataConfig, generate_seg_data
        from refpose_cv.training.seg_train import SegRecipe, export_segmenter_onnx, train_segmenter
    except ModuleNotFoundError as exc:
        raise click.ClickException(f"{exc.name} is missing: pip install 'refpose-cv[train]'") from exc
    import dataclasses

    data_cfg = SegDataConfig(**(V2_DATA if hard else {}))
    if smoke:
        data_cfg = dataclasses.replace(data_cfg, queries_per_object=4)
    if queries_per_object is not None:
        data_cfg = dataclasses.replace(data_cfg, queries_per_object=queries_per_object)
    recipe = SegRecipe(seed=seed)
    if smoke:
        recipe = dataclasses.replace(recipe, max_steps=4, val_every=2, batch=4, val_fraction=0.5)
    changes = {k: v for k, v in dict(max_steps=steps, max_seconds=None if max_minutes is None else 60.0 * max_minutes)
               .items() if v is not None}
    recipe = dataclasses.replace(recipe, **changes)
    counts = dict(n_procedural=2, n_urdf=0, everyday=False) if smoke else dict(n_procedural=30, n_urdf=30)
    objects = object_set("train", seed=seed, **counts)[:max_objects]
    out_dir.mkdir(parents=True, exist_ok=True)
    data_path = generate_seg_data(out_dir / "seg_data.npz", data_cfg, objects=objects, seed=seed, threads=threads,
                                  max_seconds=None if max_data_minutes is None else 60.0 * max_data_minutes,
                                  on_object=lambda d, n, s: click.echo(f"crops: object {d}/{n} ({s:.1f} s)", err=True))
    summary = train_segmenter([data_path, *extra_data], out_dir, recipe, threads=threads, on_val=lambda s, h: click.echo(
        f"step {s}: loss {h['loss']:.4f}, val IoU {h['iou']:.3f} (box filled {h['box_iou']:.3f})", err=True))
    onnx_path, err = export_segmenter_onnx(out_dir / "best.pt", out_dir / onnx_name,
                                           metadata={"hardware": summary["hardware"],
                                                     "train_seconds": f"{summary['seconds']:.0f}",
                                                     "data_seconds": f"{summary['data_seconds']:.0f}",
                                                     "data": json.dumps(dataclasses.asdict(data_cfg))})
    summary.update(data=dataclasses.asdict(data_cfg), onnx=str(onnx_path), onnx_max_abs_diff=err,
                   extra_data=[str(p) for p in extra_data])
    (out_dir / "summary.json").write_text(json.dumps(summary, indent=1))
    if install:
        from models_onnx import model_path

        shutil.copyfile(onnx_path, model_path(onnx_name))
    click.echo(f"box segmenter: {summary['steps']} steps in {summary['seconds']:.0f} s ({summary['hardware']}) on "
               f"{summary['n_train_queries']} crops, data {summary['data_seconds']:.0f} s, best val IoU "
               f"{summary['best_val']['iou']:.3f} (box filled {summary['best_val']['box_iou']:.3f}), "
               f"|onnx - torch| {err:.1e} -> {onnx_path}")
