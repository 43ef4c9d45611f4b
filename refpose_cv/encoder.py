"""A frozen ImageNet encoder (MobileNetV2's first 14 blocks) run by onnxruntime on the CPU.

``models_onnx/appearance_encoder.onnx`` (made once by :mod:`refpose_cv.training.appearance_encoder`; card
``models_onnx/appearance_encoder.md``) maps BGR images to two feature maps: ``feat8`` (32 channels at 1/8 of
the input side) and ``feat16`` (96 channels at 1/16). The graph normalises its input itself, so crops are
passed as the project keeps them (uint8 BGR). No torch here.

Another file with the same interface (input ``images``, outputs ``feat8`` and ``feat16``; the channel counts
are read from the graph) can replace it, e.g. ``appearance_encoder_lite0.onnx`` (EfficientNet-Lite0, 40 and 112
channels; ``EstimatorConfig.encoder_model``).

Typical use::

    with AppearanceEncoder() as enc:            # one session per estimator, closed with it
        f = enc.encode(crops_bgr)               # (B, S, S, 3) uint8 -> (B, 96, s/16, s/16) float32
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import cv2
import numpy as np

from .errors import ImageError, InputError
from .onnx_session import ModelNotFoundError, OnnxModel, file_digest, open_model

__all__ = ["AppearanceEncoder", "EncoderNotFoundError", "default_encoder_path"]

_STRIDES = {"feat8": 8, "feat16": 16}  # output name -> stride; the channels are the graph's


class EncoderNotFoundError(ModelNotFoundError):
    """The encoder's ONNX file is missing or unreadable."""


def default_encoder_path() -> Path:
    """The installed ``models_onnx/appearance_encoder.onnx``."""
    from models_onnx import model_path

    return model_path("appearance_encoder.onnx")


def _graph_channels(session, path: Path) -> dict:
    """Output name -> channels of an encoder graph; raises :class:`EncoderNotFoundError` for another interface."""
    inputs = [i.name for i in session.get_inputs()]
    outputs = {o.name: o.shape for o in session.get_outputs()}
    if inputs != ["images"] or any(n not in outputs for n in _STRIDES) or \
            any(not isinstance(outputs[n][1], int) for n in _STRIDES):
        raise EncoderNotFoundError(f"model_path: {path} is not an appearance encoder (expected input 'images' and "
                                   f"outputs 'feat8', 'feat16' with fixed channels; got {inputs}, {outputs})")
    return {n: int(outputs[n][1]) for n in _STRIDES}


class AppearanceEncoder(OnnxModel):
    """Feature maps of BGR crops from the frozen ImageNet encoder.

    Parameters
    ----------
    model_path : ONNX file; default the shipped ``models_onnx/appearance_encoder.onnx``. Any graph with input
        ``images`` (B, 3, H, W) float32 BGR 0..255 and outputs ``feat8`` (B, C8, H/8, W/8), ``feat16``
        (B, C16, H/16, W/16) float32 (channels fixed in the graph; ``channels_of`` holds them).
    output : "feat16" (stride 16; 96 channels in the default file) or "feat8" (stride 8; 32).
    input_size : side s, in pixels, the crops are area-resized to before encoding (a multiple of 16).
    intra_op_num_threads : onnxruntime threads (2: the project's CPU budget).
    batch : images per onnxruntime call. Small batches are faster on the CPU and bound the memory: the 36
        rotated 128-px query crops took 0.11 s of CPU in batches of 4 against 0.19 s in one batch, and encoding
        128 templates raised the peak RSS by ~90 MB in batches of 16 against ~360 MB in batches of 64
        (onnxruntime's arena keeps its largest allocation); the features are identical (checked bit for bit).

    The session is created here and freed by :meth:`close` (or ``with``); a use after close raises
    :class:`~refpose_cv.errors.ClosedError`.
    """

    def __init__(self, model_path=None, *, output: Literal["feat8", "feat16"] = "feat16", input_size: int = 128,
                 intra_op_num_threads: int = 2, batch: int = 4):
        path = Path(model_path) if model_path is not None else default_encoder_path()
        if output not in _STRIDES:
            raise InputError(f"output: expected 'feat8' or 'feat16', got {output!r}")
        if isinstance(input_size, bool) or not isinstance(input_size, (int, np.integer)) or input_size < 16 \
                or input_size % 16:
            raise InputError(f"input_size: expected a positive multiple of 16 pixels, got {input_size!r}")
        for name, value in (("intra_op_num_threads", intra_op_num_threads), ("batch", batch)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < 1:
                raise InputError(f"{name}: expected an integer >= 1, got {value!r}")
        # No busy-waiting between the small per-batch kernels: the CPU is shared with flow, PnP and rendering.
        self._hold(encoder=open_model(
            path, what="the appearance encoder", threads=intra_op_num_threads, allow_spinning=False,
            hint="export it with 'python -m refpose_cv.training.appearance_encoder' (extra 'train')",
            error=EncoderNotFoundError))
        try:
            self.channels_of = _graph_channels(self._live("encoder"), path)
        except EncoderNotFoundError:
            self.close()
            raise
        self.model_path = path
        self.output = output
        self.input_size = int(input_size)
        self.batch = int(batch)
        self.channels, self.stride = self.channels_of[output], _STRIDES[output]
        self.digest = file_digest(path)

    @property
    def feature_size(self) -> int:
        """Side h = w of the feature maps: ``input_size // stride``."""
        return self.input_size // self.stride

    def cache_params(self) -> dict:
        """What features computed by this encoder depend on (for cache keys)."""
        return {"encoder": self.digest, "output": self.output, "input_size": self.input_size}

    # -- encoding --------------------------------------------------------------------------
    def encode(self, crops_bgr: np.ndarray) -> np.ndarray:
        """Feature maps of a batch of crops.

        Parameters
        ----------
        crops_bgr : (B, S, S, 3) uint8 BGR, any S >= 16 (area-resized to ``input_size``).

        Returns
        -------
        (B, C, h, w) float32, C = ``channels``, h = w = ``feature_size``; B may be 0.
        """
        return self.encode_maps(crops_bgr, (self.output,))[self.output]

    def encode_maps(self, crops_bgr: np.ndarray, names=("feat8", "feat16")) -> dict:
        """Several feature maps of the same crops from one run of the graph (it computes both anyway).

        Parameters
        ----------
        crops_bgr : (B, S, S, 3) uint8 BGR, as :meth:`encode`.
        names : outputs wanted, among "feat8" and "feat16".

        Returns
        -------
        dict name -> (B, C, input_size // stride, input_size // stride) float32, C = ``channels_of[name]``.
        """
        session = self._live("encoder")
        names = tuple(names)
        if not names or any(n not in _STRIDES for n in names):
            raise InputError(f"names: expected outputs among 'feat8', 'feat16', got {names!r}")
        x = np.asarray(crops_bgr)
        if x.ndim != 4 or x.shape[-1] != 3 or x.shape[1] != x.shape[2] or x.shape[1] < 16:
            raise ImageError(f"crops_bgr: expected (B, S, S, 3) uint8 BGR with S >= 16, got shape {x.shape}")
        if x.dtype != np.uint8:
            raise ImageError(f"crops_bgr: expected dtype uint8, got {x.dtype}")
        s = self.input_size
        out = {n: np.empty((len(x), self.channels_of[n], s // _STRIDES[n], s // _STRIDES[n]), np.float32)
               for n in names}
        for i in range(0, len(x), self.batch):
            chunk = x[i:i + self.batch]
            if chunk.shape[1] != s:
                chunk = np.stack([cv2.resize(c, (s, s), interpolation=cv2.INTER_AREA) for c in chunk])
            images = np.ascontiguousarray(chunk.transpose(0, 3, 1, 2), dtype=np.float32)
            for n, f in zip(names, session.run(list(names), {"images": images})):
                out[n][i:i + len(chunk)] = f
        return out
