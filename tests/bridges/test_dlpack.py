"""DLPack exchange: zero-copy where DLPack allows it, explicit and reported copies elsewhere."""

import warnings

import numpy as np
import pytest

torch = pytest.importorskip("torch")

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

import bridges  # noqa: E402
from bridges import BridgeCopyError, BridgeCopyWarning, to_jax, to_torch  # noqa: E402


def shares(array, tensor) -> bool:
  return array.unsafe_buffer_pointer() == tensor.data_ptr()


@pytest.fixture(autouse=True)
def _fresh_counters():
  bridges.reset_transfer_stats()
  yield


# --- torch -> jax: zero-copy cases ------------------------------------------------------


@pytest.mark.parametrize("dtype", [torch.float32, torch.bool, torch.int32, torch.float16,
                                   torch.bfloat16, torch.uint8, torch.int8, torch.int16,
                                   torch.complex64])
def test_contiguous_tensors_are_shared_zero_copy(dtype):
  tensor = (torch.arange(64 * 32).reshape(64, 32) % 7).to(dtype)
  array, report = to_jax(tensor, return_report=True)
  assert shares(array, tensor)
  assert not report.copied and report.reasons == ()
  assert array.shape == (64, 32)
  if dtype == torch.bfloat16:  # NumPy has no bfloat16
    np.testing.assert_array_equal(np.asarray(array.astype(jnp.float32)),
                                  tensor.to(torch.float32).numpy())
  else:
    np.testing.assert_array_equal(np.asarray(array), tensor.numpy())


@pytest.mark.parametrize("make", [
    lambda: torch.randn(48, 16).T,
    lambda: torch.randn(2, 3, 4).permute(2, 0, 1),
    lambda: torch.randn(2, 3, 4, 5).to(memory_format=torch.channels_last),
    lambda: torch.randn(8, 32)[1:],  # offset 128 bytes: still 64-byte aligned
    lambda: torch.randn(5).as_strided((5, 1), (1, 7)),
], ids=["transposed", "permuted", "channels_last", "aligned_row_slice", "size1_axes"])
def test_compact_layouts_are_shared_zero_copy(make):
  tensor = make()
  array, report = to_jax(tensor, return_report=True)
  assert not report.copied
  assert shares(array, tensor)
  np.testing.assert_array_equal(np.asarray(array), tensor.numpy())
  # The shared array computes correctly under jit too.
  np.testing.assert_allclose(np.asarray(jax.jit(lambda x: 2 * x)(array)), 2 * tensor.numpy())


def test_tensors_that_require_grad_are_detached_without_a_copy():
  tensor = torch.randn(6, 5, requires_grad=True)
  array, report = to_jax(tensor, return_report=True)
  assert report.detached and not report.copied
  assert shares(array, tensor)


def test_writes_to_the_tensor_are_seen_by_the_shared_array():
  tensor = torch.zeros(16)
  array = to_jax(tensor)
  tensor[3] = 5.0
  assert float(array[3]) == 5.0
  independent = to_jax(tensor, copy=True)
  tensor[3] = 7.0
  assert float(independent[3]) == 5.0


# --- torch -> jax: copies are explicit and reported -------------------------------------


@pytest.mark.parametrize("make, reason", [
    (lambda: torch.randn(16, 16)[:, ::2], "strides"),
    (lambda: torch.ones(1, 8).expand(4, 8), "strides"),
    (lambda: torch.arange(100, dtype=torch.float32)[1:], "unaligned"),
    (lambda: torch.randn(4, dtype=torch.complex64).conj(), "conjugate"),
], ids=["strided_slice", "expanded", "unaligned", "conjugate"])
def test_unshareable_tensors_are_copied_with_a_counted_warning(make, reason):
  tensor = make()
  with pytest.warns(BridgeCopyWarning, match=reason):
    array, report = to_jax(tensor, return_report=True)
  assert report.copied and reason in report.reasons
  assert not shares(array, tensor)
  np.testing.assert_array_equal(np.asarray(array), tensor.resolve_conj().numpy())
  stats = bridges.transfer_stats()
  assert stats.copies == 1 and stats.warnings == 1 and stats.reasons[reason] == 1
  assert stats.bytes_copied == array.nbytes


def test_jax_alone_would_copy_an_unaligned_buffer_silently():
  # The fact the bridge guards against: DLPack gives a different buffer, no warning.
  tensor = torch.arange(100, dtype=torch.float32)[1:]
  assert tensor.data_ptr() % 64 != 0
  with warnings.catch_warnings():
    warnings.simplefilter("error")
    array = jax.dlpack.from_dlpack(tensor)
  assert not shares(array, tensor)


def test_on_copy_raise_refuses_and_allow_is_silent_but_counted():
  tensor = torch.randn(8, 8)[:, ::2]
  with pytest.raises(BridgeCopyError, match="tensor"):
    to_jax(tensor, on_copy="raise")
  assert isinstance(BridgeCopyError("x"), ValueError)
  with warnings.catch_warnings():
    warnings.simplefilter("error")
    array = to_jax(tensor, on_copy="allow")
  np.testing.assert_array_equal(np.asarray(array), tensor.numpy())
  stats = bridges.transfer_stats()
  assert stats.copies == 1 and stats.warnings == 0 and stats.transfers == 1


def test_requested_copy_does_not_warn():
  tensor = torch.randn(32)
  with warnings.catch_warnings():
    warnings.simplefilter("error")
    array, report = to_jax(tensor, copy=True, on_copy="raise", return_report=True)
  assert report.copied and report.reasons == ("requested",)
  assert not shares(array, tensor)


@pytest.mark.parametrize("dtype, target", [(torch.int64, jnp.int32), (torch.float64, jnp.float32)])
def test_64_bit_tensors_raise_by_default_and_cast_explicitly_on_request(dtype, target):
  tensor = torch.arange(10).to(dtype)
  # Plain DLPack downcasts silently while x64 is off.
  assert jax.dlpack.from_dlpack(tensor).dtype == target
  with pytest.raises(ValueError, match="dtype_policy"):
    to_jax(tensor)
  with warnings.catch_warnings():
    warnings.simplefilter("error")
    array, report = to_jax(tensor, dtype_policy="cast", return_report=True)
  assert array.dtype == target and report.reasons == ("dtype",)
  np.testing.assert_array_equal(np.asarray(array), np.arange(10))


def test_casts_that_would_change_values_raise():
  with pytest.raises(ValueError, match="do not fit"):
    to_jax(torch.tensor([2 ** 40]), dtype_policy="cast")
  with pytest.raises(ValueError, match="overflow"):
    to_jax(torch.tensor([1e300], dtype=torch.float64), dtype_policy="cast")


def test_64_bit_tensors_are_shared_when_x64_is_on():
  tensor = torch.arange(32, dtype=torch.int64)
  with jax.enable_x64(True):
    array, report = to_jax(tensor, return_report=True)
    assert array.dtype == jnp.int64
    assert shares(array, tensor) and not report.copied


def test_invalid_arguments_are_named():
  with pytest.raises(ValueError, match="tensor"):
    to_jax(np.zeros(3))
  with pytest.raises(ValueError, match="on_copy"):
    to_jax(torch.zeros(3), on_copy="never")
  with pytest.raises(ValueError, match="dtype_policy"):
    to_jax(torch.zeros(3), dtype_policy="truncate")
  with pytest.raises(ValueError, match="array"):
    to_torch(np.zeros(3))


def test_empty_tensors_transfer_without_a_copy():
  array, report = to_jax(torch.empty(0, 3), return_report=True)
  assert array.shape == (0, 3) and not report.copied


# --- jax -> torch --------------------------------------------------------------------------


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.bool_, jnp.int32, jnp.bfloat16, jnp.uint8])
def test_jax_arrays_are_shared_zero_copy(dtype):
  array = (jnp.arange(64 * 16).reshape(64, 16) % 5).astype(dtype)
  tensor, report = to_torch(array, return_report=True)
  assert shares(array, tensor) and not report.copied
  assert not tensor.requires_grad
  np.testing.assert_array_equal(tensor.to(torch.float32).numpy(),
                                np.asarray(array.astype(jnp.float32)))


def test_writing_through_a_torch_view_mutates_the_jax_array():
  # The documented hazard; copy=True gives an independent tensor.
  array = jnp.arange(8.0)
  view = to_torch(array)
  view[0] = 42.0
  assert float(array[0]) == 42.0
  copy, report = to_torch(array, copy=True, return_report=True)
  assert report.copied and report.reasons == ("requested",)
  copy[1] = -1.0
  assert float(array[1]) == 1.0


def test_round_trip_keeps_the_buffer():
  tensor = torch.randn(12, 7).T
  back = to_torch(to_jax(tensor))
  assert back.data_ptr() == tensor.data_ptr()
  assert back.stride() == tensor.stride()
  np.testing.assert_array_equal(back.numpy(), tensor.numpy())


def test_to_torch_refuses_tracers_and_deleted_arrays():
  with pytest.raises(ValueError, match="tracer"):
    jax.jit(lambda x: to_torch(x))(jnp.ones(3))
  array = jnp.ones(3)
  array.delete()
  with pytest.raises(ValueError, match="deleted"):
    to_torch(array)


def test_stats_count_every_transfer():
  to_jax(torch.zeros(4))
  to_torch(jnp.zeros(4))
  to_jax(torch.zeros(4), copy=True)
  stats = bridges.transfer_stats()
  assert (stats.transfers, stats.zero_copy, stats.copies) == (3, 2, 1)
  bridges.reset_transfer_stats()
  assert bridges.transfer_stats().transfers == 0
