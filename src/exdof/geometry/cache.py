"""Per-object tensor caches for the camera and its warps: constants built once, scratch reused.

Both are dropped when their owner is pickled or deep-copied (a DataLoader worker started by
"spawn", a deep copy of a model) and rebuilt where it lands: ``threading.local`` cannot be
pickled, and a copy would only carry tensors it can rebuild.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

import torch
from torch import Tensor

__all__ = ["ConstantCache", "Scratch"]


def _device_key(device) -> str:
    return str(torch.device(device) if device is not None else torch.device("cpu"))


class ConstantCache:
    """Constants of one object (rays, masks, indices) by key and device, each built once.

    Built outside inference mode, so one constant serves inference, no-grad and autograd
    calls alike. Callers share the tensors: never modify them in place nor hand them out.
    """

    def __init__(self) -> None:
        self._store: dict[tuple, tuple[Tensor, ...]] = {}

    def get(self, key: tuple, device, make: Callable[[], tuple[Tensor, ...]]) -> tuple[Tensor, ...]:
        """The constant ``(*key, device)``, from ``make()`` the first time."""
        full = (*key, _device_key(device))
        if full not in self._store:
            with torch.inference_mode(False):
                self._store[full] = make()
        return self._store[full]

    def __getstate__(self) -> dict:
        return {}

    def __setstate__(self, state: dict) -> None:
        self._store = {}


class Scratch:
    """Scratch tensors kept between calls, per thread, for intermediates never returned.

    Large tensors freshly allocated on every call cost more than the arithmetic on them on a
    CPU (the allocator hands the pages back and the kernel faults and zeroes them again):
    reusing them makes VCR about 2x faster. Only for use when autograd is off.
    """

    def __init__(self) -> None:
        self._local = threading.local()

    def get(self, name: str, shape: tuple[int, ...], dtype: torch.dtype, device) -> Tensor:
        """An uninitialised ``shape`` tensor of ``dtype`` on ``device``, the same one on every
        call with these arguments from this thread (unless many other shapes came between)."""
        store = self._local.__dict__
        key = (name, dtype, _device_key(device), tuple(shape))  # by shape too: callers alternate image and mask warps
        t = store.get(key)
        if t is None or t.is_inference() != torch.is_inference_mode_enabled():
            if len(store) > 32:  # many shapes seen: start again rather than grow
                store.clear()
            t = store[key] = torch.empty(shape, dtype=dtype, device=device)
        return t

    def __getstate__(self) -> dict:
        return {}

    def __setstate__(self, state: dict) -> None:
        self._local = threading.local()
