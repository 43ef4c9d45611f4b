"""The one context-manager protocol of the objects that hold resources (GL contexts, onnxruntime sessions).

A class derives from :class:`Closing` and defines ``close()`` (safe to call twice); ``with Obj() as o:`` then
closes ``o`` on leaving the block, also when it raises.
"""

from __future__ import annotations

__all__ = ["Closing"]


class Closing:
    """Mixin: ``__enter__`` returns the object, ``__exit__`` calls its ``close()`` (which subclasses define)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:  # pragma: no cover - every subclass defines it
        raise NotImplementedError(f"{type(self).__name__} defines no close()")
