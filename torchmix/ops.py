"""Warp kernels as differentiable PyTorch ops.

One generic op, :func:`launch`, runs any kernel of :mod:`torchmix.kernels` on torch
tensors. Its arguments follow ``wp.launch``: the kernel's parameters in order, split
into ``inputs`` and ``outputs``. Tensors are passed to Warp without copies
(``wp.from_torch`` of ``t.detach()``, with the Warp dtype read from the kernel's
signature); other values (floats, ints, hash-grid ids) pass through unchanged.

Two paths:

* fast (no gradient wanted: ``torch.is_grad_enabled()`` is off, or no floating input
  requires grad, or the kernel has no floating output): a plain ``wp.launch`` into the
  given output tensors; nothing is recorded. Views of long-lived buffers can be cached
  with :func:`cache_view`, and the launch itself is recorded once
  (``wp.launch(record_cmd=True)``) and replayed while its arguments are the same
  (tensors by pointer, shape, strides and dtype): a repeated launch skips Warp's
  argument packing (a 2D step of 100 particles on the CPU: 1.26-1.33 -> 0.94-1.01 ms,
  same run; `TORCHMIX_LAUNCH_CACHE=0` turns it off).
* differentiable: a ``torch.autograd.Function`` (:class:`_KernelFunction`) whose
  forward launches the kernel into the given (fresh) output tensors and saves the
  input tensors; its backward launches Warp's adjoint kernel
  (``wp.launch(..., adjoint=True)``) on PyTorch's current stream with torch-owned
  adjoint buffers: zeros for every floating input, a copy of the incoming gradient for
  every floating output. The adjoint of a floating input is its gradient.

Rules the kernels follow so that the adjoint is exact: every output entry is written
once and never read back by the kernel; outputs are not inputs (or, on the fast path
only, an output may alias the input of the same particle: ``dfsph.apply_pressure``).
Integer arrays (neighbour lists, counts, health and guard counters) carry no gradient:
neighbour indices are piecewise constant in the positions. Integer outputs are written
in place on both paths (the backward pass gives the kernel scratch copies of them).
Scalar (by-value) kernel arguments get no adjoint from Warp; a parameter that needs a
gradient is therefore a 1-element array in the kernel signature.

Why ``torch.autograd.Function`` and not ``torch.library.custom_op``: a custom op needs
a fixed schema per kernel (a Warp kernel object is not a valid op argument), costs a
dispatcher round trip per launch, and would buy ``torch.compile(fullgraph=True)`` for
single ops only: the solver's step cannot be one graph anyway (the pressure solvers
test convergence on the host, the hash grid is rebuilt, emitters are host-scheduled).
Under ``torch.compile`` a step runs with graph breaks around each launch.
"""

from __future__ import annotations

import contextlib
import functools
import os
from collections.abc import Sequence
from typing import Any

import torch
import warp as wp
from torch.autograd.function import once_differentiable

__all__ = ["launch", "cache_view", "warp_stream"]

_SPECS: dict[Any, tuple] = {}
_VIEW_ATTR = "_torchmix_warp_view"


def _spec(kernel) -> tuple:
    """Per kernel parameter: (is_array, warp dtype, is_floating)."""
    spec = _SPECS.get(kernel)
    if spec is None:
        out = []
        for arg in kernel.adj.args:
            t = arg.type
            if wp.types.is_array(t):
                scalar = getattr(t.dtype, "_wp_scalar_type_", t.dtype)
                out.append((True, t.dtype, scalar in (wp.float16, wp.float32, wp.float64)))
            else:
                out.append((False, t, False))
        spec = _SPECS[kernel] = tuple(out)
    return spec


def cache_view(t: torch.Tensor, dtype) -> Any:
    """Cache the Warp view of a long-lived tensor (a solver buffer) on the tensor.

    Only for tensors that live as long as their owner: the view holds a reference to
    the tensor, so the pair is freed by the garbage collector, not by reference counts.
    """
    arr = wp.from_torch(t.detach(), dtype=dtype)
    views = t.__dict__.get(_VIEW_ATTR)
    if views is None:
        views = {}
        setattr(t, _VIEW_ATTR, views)
    views[dtype] = arr
    return arr


def _view(t: torch.Tensor, dtype) -> Any:
    views = t.__dict__.get(_VIEW_ATTR)
    if views is not None:
        arr = views.get(dtype)
        if arr is not None:
            return arr
    return wp.from_torch(t.detach().contiguous(), dtype=dtype)


_STREAMS: dict[int, Any] = {}


def warp_stream(device: torch.device):
    """Warp's handle on PyTorch's current CUDA stream of ``device`` (None on CPU);
    one Warp stream object per CUDA stream, made once."""
    if device.type != "cuda":
        return None
    ts = torch.cuda.current_stream(device)
    ws = _STREAMS.get(ts.cuda_stream)
    if ws is None:
        ws = _STREAMS[ts.cuda_stream] = wp.stream_from_torch(ts)
    return ws


@functools.cache
def _cpu_device():
    return wp.get_device("cpu")


# Recorded launches of the fast path (``wp.launch(record_cmd=True)``), replayed while
# every argument is the same: a tensor by (pointer, shape, strides, dtype), which fixes
# its Warp array struct exactly, any other value by equality. Replaying skips Warp's
# argument packing, most of a small launch's host cost.
_CMDS: dict[tuple, Any] = {}
_CMDS_MAX = 4096
# TORCHMIX_LAUNCH_CACHE=0 turns the replay off (every launch packs its arguments)
_CACHE_ON = os.environ.get("TORCHMIX_LAUNCH_CACHE", "1") != "0"


# inside a graph capture every launch goes through wp.launch, which Warp records (a
# replayed command would bypass the CPU capture's recorder)
_CAPTURING = 0


@contextlib.contextmanager
def capturing():
    """Launches of this block are plain ``wp.launch`` calls (for ``wp.ScopedCapture``)."""
    global _CAPTURING
    _CAPTURING += 1
    try:
        yield
    finally:
        _CAPTURING -= 1


def _key(v) -> Any:
    if isinstance(v, torch.Tensor):
        if not v.is_contiguous():  # its view would be a temporary copy: never cached
            raise TypeError
        return (v.data_ptr(), v.shape, v.stride(), v.dtype)
    return v


def _value_key(v) -> Any:
    if isinstance(v, torch.Tensor):  # a by-value argument is packed as its current value
        raise TypeError
    return v


def _size(dim) -> int:
    if isinstance(dim, int):
        return dim
    n = 1
    for d in dim:
        n *= int(d)
    return n


def _fast_launch(kernel, dim, spec, values, device, stream, block_dim=None) -> None:
    if not _CACHE_ON or _CAPTURING or not _size(dim):  # (no record for 0 threads)
        wp.launch(kernel, dim=dim, inputs=_args(spec, values),
                  device=device if stream is None else None, stream=stream,
                  block_dim=block_dim)
        return
    try:
        key = (kernel, dim, block_dim, id(device), id(stream),
               *[_key(v) if sp[0] else _value_key(v) for sp, v in zip(spec, values, strict=True)])
        cmd = _CMDS.get(key)
    except TypeError:  # unhashable by-value argument or non-contiguous tensor
        key = cmd = None
    if cmd is None:
        cmd = wp.launch(kernel, dim=dim, inputs=_args(spec, values),
                        device=device if stream is None else None, stream=stream,
                        block_dim=block_dim, record_cmd=True)
        if cmd is None:  # nothing recorded (Warp had nothing to launch): launch plainly
            wp.launch(kernel, dim=dim, inputs=_args(spec, values),
                      device=device if stream is None else None, stream=stream,
                      block_dim=block_dim)
            return
        if key is not None:
            # keep the packed parameters only (raw pointers), not the arrays: the
            # command must not keep the tensors alive
            cmd.fwd_args = cmd.adj_args = None
            if len(_CMDS) >= _CMDS_MAX:
                _CMDS.clear()
            _CMDS[key] = cmd
    cmd.launch(stream)


def _args(spec, values) -> list:
    return [_view(v, sp[1]) if (sp[0] and isinstance(v, torch.Tensor)) else v
            for sp, v in zip(spec, values, strict=True)]


def _device_of(values) -> torch.device:
    for v in values:
        if isinstance(v, torch.Tensor):
            return v.device
    return torch.device("cpu")


def launch(kernel, dim: int, inputs: Sequence, outputs: Sequence,
           stream=None, device=None, tile: int | None = None,
           block_dim: int | None = None) -> tuple:
    """Launch ``kernel`` over ``dim`` threads; returns the outputs as tensors.

    ``inputs + outputs`` are the kernel's parameters in order. Outputs are written in
    place into the given tensors; when the launch is recorded for autograd the
    returned floating outputs are those tensors with a ``grad_fn`` (pass new tensors
    then: a tensor that autograd saved must not be written again). ``stream`` is the
    Warp stream to use on CUDA (default: PyTorch's current stream); ``device`` the
    Warp device on CPU (default: that of the first tensor argument). ``tile``: a tiled
    launch (``wp.launch_tiled``) of ``dim`` blocks of ``tile`` threads (no gradient).
    ``block_dim``: CUDA threads per block of a plain launch (default: Warp's).
    """
    spec = _spec(kernel)
    values = list(inputs) + list(outputs)
    if len(values) != len(spec):
        raise TypeError(f"{kernel.key}: {len(values)} arguments given, the kernel takes "
                        f"{len(spec)}")
    n_in = len(inputs)
    float_out = [k for k in range(n_in, len(values)) if spec[k][2]]
    record = (
        torch.is_grad_enabled()
        and bool(float_out)
        and any(isinstance(v, torch.Tensor) and v.requires_grad for v in inputs)
    )
    if tile is not None:
        if record:
            raise TypeError(f"{kernel.key}: a tiled launch is not differentiable")
        dim = (*((dim,) if isinstance(dim, int) else dim), tile)
        block_dim = tile
    if not record:
        if stream is None and device is None:
            tdev = _device_of(values)
            if tdev.type == "cuda":
                stream = warp_stream(tdev)
            else:
                device = _cpu_device()
        _fast_launch(kernel, dim, spec, values, device, stream, block_dim)
        return tuple(outputs)
    tensor_pos = [k for k in range(n_in) if isinstance(values[k], torch.Tensor)]
    out_pos = [k for k in range(n_in, len(values)) if isinstance(values[k], torch.Tensor)]
    call = _Call(kernel, dim, spec, values, tensor_pos, out_pos, float_out)
    results = _KernelFunction.apply(call, tuple(values[k] for k in out_pos),
                                    *[values[k] for k in tensor_pos])
    if not isinstance(results, tuple):
        results = (results,)
    out = list(outputs)
    for k, r in zip(float_out, results, strict=True):
        out[k - n_in] = r
    return tuple(out)


class _Call:
    """The non-tensor part of a launch: kernel, dim, by-value arguments, positions."""

    __slots__ = ("kernel", "dim", "spec", "values", "tensor_pos", "out_pos", "float_out",
                 "out_meta")

    def __init__(self, kernel, dim, spec, values, tensor_pos, out_pos, float_out):
        self.kernel, self.dim, self.spec = kernel, dim, spec
        # no tensor references here: inputs are saved by save_for_backward, outputs are
        # never read (the backward pass replays the forward into scratch outputs)
        self.values = [None if isinstance(v, torch.Tensor) else v for v in values]
        self.out_meta = [(values[k].shape, values[k].dtype) for k in out_pos]
        self.tensor_pos, self.out_pos, self.float_out = tensor_pos, out_pos, float_out


class _KernelFunction(torch.autograd.Function):
    @staticmethod
    def forward(ctx, call: _Call, outputs: tuple, *tensors):
        values = list(call.values)
        for k, t in zip(call.tensor_pos, tensors, strict=True):
            values[k] = t
        for k, t in zip(call.out_pos, outputs, strict=True):
            values[k] = t
        device = _device_of(tensors)
        stream = warp_stream(device)
        wp.launch(call.kernel, dim=call.dim, inputs=_args(call.spec, values),
                  device=wp.device_from_torch(device) if stream is None else None,
                  stream=stream)
        ctx.call = call
        ctx.device = device
        ctx.save_for_backward(*tensors)
        return tuple(values[k] for k in call.float_out)

    @staticmethod
    @once_differentiable
    def backward(ctx, *grads):
        call, device = ctx.call, ctx.device
        spec = call.spec
        fwd = list(call.values)
        adj: list = [None] * len(fwd)
        for k, t in zip(call.tensor_pos, ctx.saved_tensors, strict=True):
            fwd[k] = t
            if t.is_floating_point():
                adj[k] = torch.zeros_like(t)
        grad_of = dict(zip(call.float_out, grads, strict=True))
        for k, (shape, dtype) in zip(call.out_pos, call.out_meta, strict=True):
            fwd[k] = torch.zeros(shape, dtype=dtype, device=device)
            if k in grad_of:
                g = grad_of[k]
                adj[k] = (torch.zeros(shape, dtype=dtype, device=device) if g is None
                          else g.detach().to(dtype).contiguous().clone())
        # fresh forward views (not the cached ones of the engine's buffers), each with
        # its adjoint as .grad: Warp sends the adjoint of a view taken inside the kernel
        # (a table's row, rho_k[b]) to the forward array's .grad, not to adj_inputs
        fwd_w = [wp.from_torch(v.detach().contiguous(), dtype=spec[k][1])
                 if (spec[k][0] and isinstance(v, torch.Tensor)) else v
                 for k, v in enumerate(fwd)]
        adj_w = [_view(a, spec[k][1]) if isinstance(a, torch.Tensor)
                 else (None if spec[k][0] else _zero_like_scalar(fwd[k]))
                 for k, a in enumerate(adj)]
        for k, a in enumerate(adj_w):
            if isinstance(a, wp.array) and isinstance(fwd_w[k], wp.array):
                fwd_w[k].grad = a
        stream = warp_stream(device)
        wp.launch(call.kernel, dim=call.dim, inputs=fwd_w, adj_inputs=adj_w, adjoint=True,
                  device=wp.device_from_torch(device) if stream is None else None,
                  stream=stream)
        out: list = [None, None]
        for i, k in enumerate(call.tensor_pos):
            out.append(adj[k] if ctx.needs_input_grad[i + 2] else None)
        return tuple(out)


def _zero_like_scalar(value):
    """The adjoint placeholder of a by-value argument (Warp discards it)."""
    if isinstance(value, bool):
        return False
    if isinstance(value, int):
        return 0
    if isinstance(value, float):
        return 0.0
    try:
        return type(value)()
    except TypeError:
        return value
