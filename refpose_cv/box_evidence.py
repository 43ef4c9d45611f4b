"""Box-only evidence for the final choice among refined hypotheses (issue 9, items 2 and 3).

With a detection box and no mask, the hypotheses are compared on a mask that GrabCut estimated from the box
alone (:func:`refpose_cv.objmask.box_object_mask`): in clutter it often holds background, and the score then
favours a hypothesis that fits the wrong region. After the hypotheses' first refinement iterations the best of
them is a much better prior of where the object is than the box, so

* :func:`iterated_mask` renders its silhouette and re-seeds GrabCut with it (or takes the silhouette cut by
  the first mask directly), and the hypotheses are compared again on that mask;
* :func:`encoder_similarity` rates each hypothesis by the frozen ImageNet encoder's feature similarity
  (:mod:`refpose_cv.encoder`, the session the encoder selector already holds) between its render and the
  query inside its rendered silhouette: appearance, not edges, so clutter edges do not count.

Poses are ``cam_from_obj`` (4, 4) float64, mm; boxes [x, y, w, h] pixels.
"""

from __future__ import annotations

from typing import Literal, Optional, Sequence

import cv2
import numpy as np

from .errors import InputError
from .flips import compared_region, render_on_crop
from .mesh import Mesh
from .objmask import BoxMaskParams, iterate_box_mask, silhouette_in_image
from .render import Renderer

__all__ = ["iterated_mask", "encoder_similarity", "encoder_of"]

MaskMode = Literal["grabcut", "silhouette"]


def iterated_mask(image_bgr: np.ndarray, K: np.ndarray, bbox, mesh: Mesh, renderer: Renderer,
                  cam_from_obj: np.ndarray, first_mask: Optional[np.ndarray],
                  mode: MaskMode = "grabcut") -> Optional[np.ndarray]:
    """The object's mask in the box, estimated again from a hypothesis' rendered silhouette.

    Parameters
    ----------
    image_bgr : (H, W, 3) uint8 BGR; K : (3, 3) its camera; bbox : [x, y, w, h] detection box, px.
    mesh, renderer : the object (mm) and the renderer; cam_from_obj : (4, 4) the hypothesis, mm.
    first_mask : (H, W) bool, the mask estimated from the box alone, or None.
    mode : "grabcut": GrabCut seeded by the silhouette (:func:`refpose_cv.objmask.iterate_box_mask`);
        "silhouette": the silhouette inside the box, cut by ``first_mask`` where they overlap by half or more.
        Both work on the crop of :class:`~refpose_cv.objmask.BoxMaskParams` (defaults).

    Returns
    -------
    (H, W) bool mask, or None when the silhouette misses the box (the first mask is then kept).
    """
    if mode not in ("grabcut", "silhouette"):
        raise InputError(f"mode: expected 'grabcut' or 'silhouette', got {mode!r}")
    params = BoxMaskParams()
    H, W = image_bgr.shape[:2]
    sil = silhouette_in_image(renderer, mesh, cam_from_obj, K, (H, W), bbox, size=params.size,
                              enlarge=params.enlarge)
    x, y, w, h = bbox
    box = np.zeros((H, W), bool)
    box[max(int(np.floor(y)), 0):int(np.ceil(y + h)), max(int(np.floor(x)), 0):int(np.ceil(x + w))] = True
    sil &= box
    if sil.sum() < 16:
        return None
    if mode == "grabcut":
        return iterate_box_mask(image_bgr, bbox, sil, params=params)
    if first_mask is not None:
        both = sil & first_mask
        if both.sum() >= 0.5 * sil.sum():
            return both
    return sil


def encoder_of(selector):
    """The :class:`~refpose_cv.encoder.AppearanceEncoder` an encoder or combined selector holds, else None."""
    enc = getattr(selector, "encoder", None)
    if enc is not None and hasattr(enc, "encoder"):  # CombinedSelector -> EncoderSelector -> AppearanceEncoder
        enc = enc.encoder
    return enc if hasattr(enc, "encode_maps") else None


def _unit(f: np.ndarray) -> np.ndarray:
    return f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-6)


def encoder_similarity(encoder, image_bgr: np.ndarray, K: np.ndarray, mesh: Mesh, renderer: Renderer,
                       poses: Sequence[np.ndarray], bbox, *, mask: Optional[np.ndarray] = None,
                       output: Optional[str] = None, black: bool = True, within_mask: bool = False) -> np.ndarray:
    """Mean cosine similarity of encoder features between the query and each pose's render, inside its silhouette.

    All poses are rendered on one crop around ``bbox`` (enlarged 1.1) at the encoder's input size, on a black
    background as the templates are; each feature cell counts by the share of it the silhouette covers.

    Parameters
    ----------
    encoder : an open :class:`~refpose_cv.encoder.AppearanceEncoder`.
    image_bgr : (H, W, 3) uint8; K : (3, 3); poses : n (4, 4) ``cam_from_obj``, mm; bbox : [x, y, w, h] px.
    mask : (H, W) bool estimate of the object's mask, or None; given, the query's pixels farther than ~2 % of
        the crop from it are set to black (as a render's background) before encoding.
    output : the feature map compared ("feat8" or "feat16"); None: the encoder's own ``output``.
    black : with ``mask``, black the query out away from it (False: the query as it is).
    within_mask : with ``mask``, each cell counts by the share of it the silhouette (eroded 1 px) and the mask
        both cover (an occluder's cells do not count).

    Returns
    -------
    (n,) float64 in [-1, 1]; 0 for a pose whose silhouette misses the crop.
    """
    size = int(encoder.input_size)
    r = render_on_crop(image_bgr, K, mask, mesh, renderer, list(poses), bbox, size)
    query = r.query
    if r.mask is not None and black:
        k = 2 * max(1, size // 48) + 1
        near = cv2.dilate(r.mask.astype(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))) > 0
        query = np.where(near[..., None], query, 0).astype(np.uint8)
    crops = np.stack([query] + [o.rgb for o in r.renders])
    output = encoder.output if output is None else output
    f = _unit(encoder.encode_maps(crops, (output,))[output])
    n, C, h, w = f.shape
    f = f.reshape(n, C, h * w)
    out = np.zeros(len(poses), np.float64)
    for i, o in enumerate(r.renders):
        seen = compared_region(o.mask, r.mask) if within_mask and r.mask is not None else o.mask
        cells = cv2.resize(seen.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA).ravel()
        if cells.sum() < 1e-3:
            continue
        cos = (f[0] * f[i + 1]).sum(axis=0)
        out[i] = float((cos * cells).sum() / cells.sum())
    return out
