"""Zero-copy tensor exchange between torch and JAX through DLPack.

:func:`to_jax` and :func:`to_torch` share the buffer whenever DLPack allows
it and otherwise make one explicit copy and say so: every call produces a
:class:`TransferReport` (returned with ``return_report=True``) and updates
the module counters read by :func:`transfer_stats`. A copy is never silent.

What DLPack does on its own (measured with torch 2.13 CPU and jax 0.10, see
``bridges/README.md``), and what this module does about it:

* contiguous, transposed and permuted (compact) tensors of float32, bool,
  int32 and the other 8/16/32-bit types are shared zero-copy both ways;
* strided slices and expanded (broadcast) tensors are refused by JAX: they
  are made contiguous in torch first (a copy, reason ``"strides"``);
* a CPU buffer not aligned to 64 bytes is silently copied by JAX: it is
  copied explicitly in torch first (reason ``"unaligned"``);
* int64/float64/complex128/uint64 are silently downcast to 32 bits by JAX
  when ``jax_enable_x64`` is off: ``dtype_policy="raise"`` (the default)
  raises, ``dtype_policy="cast"`` casts explicitly in torch, after checking
  that integer values fit and that no finite float overflows (reason
  ``"dtype"``). With x64 on, 64-bit tensors are shared zero-copy;
* tensors that require grad cannot be exported: they are detached (no copy;
  the report says ``detached=True``, and no gradient flows to JAX);
* tensors with torch's lazy conjugate or negative bit are resolved first
  (reasons ``"conjugate"`` / ``"negative"``).

After every zero-copy import the buffer pointers are compared; a copy that
was not predicted is reported with reason ``"backend"``.

Aliasing hazard: a shared buffer is shared both ways. Writing into the torch
tensor returned by :func:`to_torch` (or into a torch tensor after handing it
to :func:`to_jax`) changes the JAX array, which JAX assumes is immutable:
jit-compiled functions that captured it as a constant, and any other array
aliasing the buffer, silently see the new values; on a GPU a donated JAX
buffer may also be freed under the tensor. Pass ``copy=True`` when either
side will write, or treat the results as read-only.

Devices: a CUDA tensor goes to the matching JAX GPU device and a JAX GPU
array to the matching CUDA device, zero-copy, with stream synchronization by
the DLPack protocol; when the other framework cannot see that device, the
data goes through the host (reason ``"device"``). The CUDA path is written
but was not run here (no GPU); ``bridges/gpu_check.py`` is the prepared
check.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import warnings
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import torch

from matisse_jax import checks

ON_COPY = ("warn", "raise", "allow")
DTYPE_POLICIES = ("raise", "cast")

# Reasons for a copy that the caller asked for; the others are "implicit" and
# go through the ``on_copy`` policy.
_EXPLICIT_REASONS = frozenset({"requested", "dtype", "device_requested"})

_CPU_ALIGNMENT = 64  # bytes; XLA:CPU copies DLPack buffers that are less aligned

_DOWNCAST = {
    torch.int64: torch.int32,
    torch.float64: torch.float32,
    torch.complex128: torch.complex64,
    torch.uint64: torch.uint32,
}


class BridgeCopyWarning(UserWarning):
  """Issued when a transfer had to copy although the caller did not ask for it."""


class BridgeCopyError(ValueError):
  """Raised with ``on_copy="raise"`` when a transfer would have to copy."""


@dataclasses.dataclass(frozen=True)
class TransferReport:
  """What one :func:`to_jax` or :func:`to_torch` call did.

  Attributes:
    direction: ``"torch->jax"`` or ``"jax->torch"``.
    copied: True when the result does not share the source buffer.
    reasons: why it copied (empty when ``copied`` is False): ``"requested"``
      (``copy=True``), ``"dtype"`` (explicit 64-to-32-bit cast),
      ``"strides"``, ``"unaligned"``, ``"conjugate"``, ``"negative"``,
      ``"device"`` (the other framework cannot see the source device),
      ``"device_requested"`` (an explicit ``device`` other than the source's),
      ``"backend"`` (DLPack copied although nothing predicted it).
    detached: True when a tensor that required grad was detached (no copy).
    shape: the shape of the result.
    nbytes: bytes of the result.
    source_dtype: dtype of the source, as a string.
    dtype: dtype of the result, as a string.
    source_device: device of the source, as a string.
    device: device of the result, as a string.
  """

  direction: str
  copied: bool
  reasons: tuple[str, ...]
  detached: bool
  shape: tuple[int, ...]
  nbytes: int
  source_dtype: str
  dtype: str
  source_device: str
  device: str


@dataclasses.dataclass(frozen=True)
class TransferStats:
  """Counters over all transfers since the last :func:`reset_transfer_stats`.

  Attributes:
    transfers: number of :func:`to_jax` and :func:`to_torch` calls that
      returned a result.
    zero_copy: how many of them shared the source buffer.
    copies: how many copied.
    bytes_copied: total bytes of the copied results.
    warnings: how many :class:`BridgeCopyWarning` were issued.
    reasons: count of each copy reason.
  """

  transfers: int
  zero_copy: int
  copies: int
  bytes_copied: int
  warnings: int
  reasons: Mapping[str, int]


class _Counters:
  def __init__(self):
    self._lock = threading.Lock()
    self.reset()

  def reset(self):
    with self._lock:
      self.transfers = 0
      self.zero_copy = 0
      self.copies = 0
      self.bytes_copied = 0
      self.warnings = 0
      self.reasons = collections.Counter()

  def record(self, report: TransferReport, warned: bool):
    with self._lock:
      self.transfers += 1
      if report.copied:
        self.copies += 1
        self.bytes_copied += report.nbytes
        self.reasons.update(report.reasons)
      else:
        self.zero_copy += 1
      self.warnings += int(warned)

  def snapshot(self) -> TransferStats:
    with self._lock:
      return TransferStats(transfers=self.transfers, zero_copy=self.zero_copy,
                           copies=self.copies, bytes_copied=self.bytes_copied,
                           warnings=self.warnings, reasons=dict(self.reasons))


_COUNTERS = _Counters()


def transfer_stats() -> TransferStats:
  """A snapshot of the transfer counters (see :class:`TransferStats`)."""
  return _COUNTERS.snapshot()


def reset_transfer_stats() -> None:
  """Sets all transfer counters to zero."""
  _COUNTERS.reset()


def _check_policy(on_copy: str) -> None:
  checks.check_choice("on_copy", on_copy, ON_COPY)


def _implicit(reasons) -> list[str]:
  return [r for r in reasons if r not in _EXPLICIT_REASONS]


def _refuse_or_warn(name: str, reasons, on_copy: str, what: str) -> bool:
  """Applies ``on_copy`` to the implicit reasons; True when it warned."""
  implicit = _implicit(reasons)
  if not implicit:
    return False
  message = f"{name} ({what}) cannot be shared zero-copy ({', '.join(implicit)})"
  if on_copy == "raise":
    raise BridgeCopyError(f"{message} and on_copy='raise'")
  if on_copy == "warn":
    warnings.warn(f"{message}; it is copied (pass on_copy='allow' to silence the warning; "
                  "transfer_stats() counts copies)", BridgeCopyWarning, stacklevel=3)
    return True
  return False


def _is_compact(shape, strides) -> bool:
  """Whether the strides are a permutation of a dense layout (size-1 axes ignored)."""
  dims = sorted((stride, size) for size, stride in zip(shape, strides) if size != 1)
  expected = 1
  for stride, size in dims:
    if stride != expected:
      return False
    expected *= size
  return True


def _x64() -> bool:
  return bool(jax.config.jax_enable_x64)


def _jax_gpu_visible() -> bool:
  try:
    return any(d.platform in ("gpu", "cuda", "rocm") for d in jax.local_devices())
  except RuntimeError:
    return False


def _checked_cast(tensor: torch.Tensor, target: torch.dtype) -> torch.Tensor:
  """Explicit 64-to-32-bit cast; raises where values would change beyond rounding."""
  if tensor.numel() and not tensor.dtype.is_floating_point and not tensor.is_complex():
    info = torch.iinfo(target)
    low, high = int(tensor.min()), int(tensor.max())
    if low < info.min or high > info.max:
      raise ValueError(f"tensor has values in [{low}, {high}] that do not fit {target}; "
                       "enable jax_enable_x64 to keep 64-bit integers")
  cast = tensor.to(target)
  if tensor.numel() and (tensor.dtype.is_floating_point or tensor.is_complex()):
    overflow = torch.isfinite(tensor) & ~torch.isfinite(cast)
    if bool(overflow.any()):
      raise ValueError(f"tensor has finite values that overflow {target}; enable "
                       "jax_enable_x64 to keep 64-bit floats")
  return cast


def _jax_device_str(array: jax.Array) -> str:
  devices = array.devices()
  return str(next(iter(devices))) if len(devices) == 1 else str(sorted(map(str, devices)))


def to_jax(tensor: torch.Tensor, *, on_copy: str = "warn", dtype_policy: str = "raise",
           copy: bool = False, device: jax.Device | None = None,
           return_report: bool = False):
  """A torch tensor as a JAX array, zero-copy whenever DLPack allows it.

  The result aliases the tensor's buffer unless the report says it copied
  (see the module docstring for the aliasing hazard: in-place writes to the
  tensor afterwards change the JAX array; pass ``copy=True`` to avoid that).

  Args:
    tensor: a ``torch.Tensor`` of any shape ``[...]``, on the CPU or a CUDA
      device. A tensor that requires grad is detached.
    on_copy: what to do when sharing is impossible and a copy is needed that
      the caller did not ask for: ``"warn"`` (a :class:`BridgeCopyWarning`),
      ``"raise"`` (a :class:`BridgeCopyError`, before copying) or
      ``"allow"``. The copy is counted and reported in every case.
    dtype_policy: for 64-bit dtypes while ``jax_enable_x64`` is off:
      ``"raise"`` (a ValueError) or ``"cast"`` (an explicit, checked cast to
      the 32-bit type in torch, which is a reported copy but not subject to
      ``on_copy``).
    copy: always return an independent copy (reason ``"requested"``).
    device: optional target ``jax.Device``; by default the JAX device that
      matches the tensor's device (the CPU for a CPU tensor, or for a CUDA
      tensor when JAX has no GPU backend, which is an implicit copy).
    return_report: also return the :class:`TransferReport`.

  Returns:
    The ``jax.Array`` with the tensor's shape ``[...]``, or ``(array,
    report)`` when ``return_report`` is True.
  """
  _check_policy(on_copy)
  checks.check_choice("dtype_policy", dtype_policy, DTYPE_POLICIES)
  checks.check_type("tensor", tensor, torch.Tensor)
  if device is not None and not isinstance(device, jax.Device):
    raise ValueError(f"device must be a jax.Device or None, got {type(device).__name__}")
  source_dtype, source_device = str(tensor.dtype), str(tensor.device)
  source_ptr = tensor.data_ptr()
  reasons: list[str] = []
  detached = tensor.requires_grad
  t = tensor.detach() if detached else tensor

  if t.dtype in _DOWNCAST and not _x64():
    if dtype_policy == "raise":
      raise ValueError(
          f"tensor has dtype {t.dtype} but JAX's 64-bit mode is off, where DLPack would "
          f"silently downcast it; pass dtype_policy='cast' to cast to {_DOWNCAST[t.dtype]} "
          "explicitly, or enable jax_enable_x64")
    reasons.append("dtype")

  cuda_to_jax = t.device.type == "cuda" and _jax_gpu_visible()
  if t.device.type != "cpu" and not cuda_to_jax:
    if device is not None and device.platform == "cpu":
      reasons.append("device_requested")
    else:
      reasons.append("device")
  if t.is_conj():
    reasons.append("conjugate")
  if t.is_neg():
    reasons.append("negative")
  if t.numel() and not _is_compact(t.shape, t.stride()):
    reasons.append("strides")
  if (t.device.type == "cpu" and t.numel() and t.data_ptr() % _CPU_ALIGNMENT
      and "strides" not in reasons):
    reasons.append("unaligned")
  if copy:
    reasons.append("requested")

  what = f"{tuple(t.shape)} {t.dtype} on {t.device}"
  warned = _refuse_or_warn("tensor", reasons, on_copy, what)

  # Make the needed copies explicitly (in torch), so that the import shares
  # the result and any further copy by DLPack is detected below.
  if "device" in reasons or "device_requested" in reasons:
    t = t.cpu()
  if "dtype" in reasons:
    t = _checked_cast(t, _DOWNCAST[t.dtype])
  if "conjugate" in reasons:
    t = t.resolve_conj()
  if "negative" in reasons:
    t = t.resolve_neg()
  if {"strides", "unaligned"} & set(reasons) and t.data_ptr() == source_ptr:
    # clone() of a compact tensor keeps its permutation (and gets an aligned
    # buffer); contiguous() packs a strided one.
    t = t.clone() if _is_compact(t.shape, t.stride()) else t.contiguous()

  try:
    array = jax.dlpack.from_dlpack(t)
  except (RuntimeError, BufferError, TypeError):
    if t.device.type == "cpu":
      raise
    # JAX sees a GPU but cannot import this tensor (another device index, a
    # layout it refuses): go through the host instead.
    reasons.append("device")
    warned = _refuse_or_warn("tensor", ["device"], on_copy, what) or warned
    t = t.cpu()
    array = jax.dlpack.from_dlpack(t)
  if t.numel() and array.unsafe_buffer_pointer() != t.data_ptr():
    reasons.append("backend")
    warned = _refuse_or_warn("tensor", ["backend"], on_copy, what) or warned
  elif "requested" in reasons and t.numel() and t.data_ptr() == source_ptr:
    # Nothing else copied: copy on the JAX side (its allocator pools buffers,
    # and the result then keeps no torch storage alive).
    array = jnp.array(array, copy=True)

  if device is not None and device not in array.devices():
    if "device_requested" not in reasons and "device" not in reasons:
      reasons.append("device_requested")
    array = jax.device_put(array, device)

  copied = bool(reasons) and tensor.numel() > 0
  if tensor.numel() and not copied:
    copied = array.unsafe_buffer_pointer() != source_ptr
    if copied:
      reasons.append("backend")
  report = TransferReport(
      direction="torch->jax", copied=copied, reasons=tuple(reasons) if copied else (),
      detached=detached, shape=tuple(array.shape), nbytes=int(array.nbytes),
      source_dtype=source_dtype, dtype=str(array.dtype), source_device=source_device,
      device=_jax_device_str(array))
  _COUNTERS.record(report, warned)
  return (array, report) if return_report else array


def _torch_device_for(array: jax.Array) -> tuple[torch.device, bool]:
  """The torch device matching the array's device, and whether torch can see it."""
  (jax_device,) = array.devices()
  if jax_device.platform == "cpu":
    return torch.device("cpu"), True
  if torch.cuda.is_available():
    return torch.device("cuda", jax_device.local_hardware_id), True
  return torch.device("cpu"), False


def to_torch(array: jax.Array, *, on_copy: str = "warn", copy: bool = False,
             device: torch.device | str | None = None, return_report: bool = False):
  """A JAX array as a torch tensor, zero-copy whenever DLPack allows it.

  The tensor aliases the array's buffer unless the report says it copied.
  Writing into it mutates the JAX array, which JAX assumes is immutable (see
  the module docstring); pass ``copy=True`` for a tensor you will write to.

  Args:
    array: a ``jax.Array`` ``[...]`` on one device (not a tracer, not
      deleted). Float (bfloat16 included), integer and bool arrays are
      shared.
    on_copy: what to do when a copy is needed that the caller did not ask
      for (the array's device is not visible to torch): ``"warn"``,
      ``"raise"`` or ``"allow"``, as for :func:`to_jax`.
    copy: always return an independent tensor (reason ``"requested"``).
    device: optional target torch device; by default the device that
      matches the array's (an explicit other device is a requested copy).
    return_report: also return the :class:`TransferReport`.

  Returns:
    The ``torch.Tensor`` ``[...]`` (``requires_grad`` False), or ``(tensor,
    report)`` when ``return_report`` is True.
  """
  _check_policy(on_copy)
  if isinstance(array, jax.core.Tracer):
    raise ValueError("array must be a concrete jax.Array, got a tracer (inside jit or vmap)")
  checks.check_type("array", array, jax.Array)
  if array.is_deleted():
    raise ValueError("array has been deleted (donated or freed)")
  if len(array.devices()) != 1:
    raise ValueError(f"array must live on one device, got {len(array.devices())} "
                     "(gather it first, e.g. with jax.device_get or a single-device put)")
  natural, visible = _torch_device_for(array)
  target = natural if device is None else torch.device(device)
  if target.type == "cuda" and target.index is None:
    target = torch.device("cuda", torch.cuda.current_device())
  reasons: list[str] = []
  if not visible:
    reasons.append("device" if device is None else "device_requested")
  elif target != natural:
    reasons.append("device_requested")
  if copy:
    reasons.append("requested")
  source_device = _jax_device_str(array)
  warned = _refuse_or_warn("array", reasons, on_copy, f"{tuple(array.shape)} {array.dtype}")

  if not visible:
    # torch cannot import from this device: go through the host.
    tensor = torch.from_dlpack(jax.device_put(array, jax.devices("cpu")[0]))
  else:
    tensor = torch.from_dlpack(array)
  if tensor.device != target:
    tensor = tensor.to(target)
  if copy and tensor.numel() and tensor.data_ptr() == array.unsafe_buffer_pointer():
    tensor = tensor.clone()
  copied = bool(reasons)
  if array.size and not copied and tensor.data_ptr() != array.unsafe_buffer_pointer():
    copied = True
    reasons.append("backend")
    warned = _refuse_or_warn("array", ["backend"], on_copy, str(array.dtype)) or warned
  report = TransferReport(
      direction="jax->torch", copied=copied and array.size > 0,
      reasons=tuple(reasons) if copied and array.size else (), detached=False,
      shape=tuple(tensor.shape), nbytes=tensor.numel() * tensor.element_size(),
      source_dtype=str(array.dtype), dtype=str(tensor.dtype), source_device=source_device,
      device=str(tensor.device))
  _COUNTERS.record(report, warned)
  return (tensor, report) if return_report else tensor
