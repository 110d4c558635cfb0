"""Neural-network layers with hand-written backpropagation, in NumPy.

Every layer is a pair of pure functions::

    y, cache = <layer>_forward(x, params...)       # cache: a NamedTuple of what backward needs
    dx, grads = <layer>_backward(dy, cache)          # grads: dict named like the params

and a thin module class around the pair (``Linear``, ``Conv2d``, ``ReLU``, ``Tanh``, ``GRU``,
``Flatten``, ``Sequential``, ``RecurrentNet``) that owns a ``params`` dict and a ``grads``
dict with the same keys. Modules hold no hidden state besides their parameters: everything
``backward`` needs travels in the cache that ``forward`` returns, so a module can be run
forward several times before any backward.

Conventions
-----------
* Layouts and equations follow PyTorch, so weights can be exchanged with ``torch.nn``:
  ``Linear.weight`` (out, in); ``Conv2d.weight`` (out_ch, in_ch, kh, kw); ``GRU.weight_ih``
  (3H, I), ``weight_hh`` (3H, H), gate order (r, z, n).
* ``Module.backward`` **accumulates** into ``module.grads`` (like ``torch``'s ``.grad``); call
  ``zero_grad()`` before a new backward pass. ``param_grads=False`` computes only the gradient
  with respect to the input (used when a loss flows through a network it does not train, e.g.
  the actor's loss through a critic); ``input_grad=False`` skips the input gradient.
* float32 by default, float64 everywhere it is asked for (gradient checks). Inputs must have
  the parameters' dtype: a mismatch is a ``ValueError``, never a silent up-cast.
* Convolutions: the public functions take NCHW like torch. Internally the fast path works in
  NHWC, with image patches in (kh, kw, C) order, so one convolution's GEMM output *is* the next
  convolution's input. The conversion is an explicit layer (``ToNHWC`` / ``ToNCHW``).
  Networks that start with the same convolution of the same images can share its patches
  (``Patches``, ``RecurrentNet.input_patches``).
* Sequences are time-major: ``(T, B, features)``, as torch's ``nn.GRU`` default.

References: Cho et al. 2014 and PyTorch's ``nn.GRU`` documentation for the GRU equations
(G1)-(G4) below; CS231n for im2col.
"""

from __future__ import annotations

import os
import sys
import tempfile
import zipfile
from typing import NamedTuple

import numpy as np
from numpy.lib.stride_tricks import as_strided

# ============================================================================ helpers

# ---------------------------------------------------------------------------- threads
# NumPy runs copies and elementwise ufuncs on one core, while the GEMMs use every BLAS
# thread. The conv layers' big copies (im2col, the input-gradient adds) and elementwise
# passes are split along the batch over a few Python threads instead: NumPy releases the
# GIL inside them, so the pieces run in parallel. Results are bit-for-bit the same.

_THREADS: int | None = None
_POOL = None
_PARALLEL_MIN_BYTES = 1 << 21  # below 2 MiB the thread hand-off costs more than it saves


def _default_threads() -> int:
    for var in ("UGVLEARN_NUM_THREADS", "OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"):
        if os.environ.get(var, "").strip().isdigit():
            return max(int(os.environ[var]), 1)
    return max(min(os.cpu_count() or 1, 8), 1)


def num_threads() -> int:
    """Threads the conv layers split their copies over: ``set_num_threads``, else the first
    of $UGVLEARN_NUM_THREADS, $OPENBLAS_NUM_THREADS, $OMP_NUM_THREADS, else the cores (<= 8).
    One BLAS thread (as ``ugvlearn train`` uses beside the env) means one thread here too."""
    global _THREADS
    if _THREADS is None:
        _THREADS = _default_threads()
    return _THREADS


def set_num_threads(n: int) -> None:
    """Use ``n`` >= 1 threads for the copies (like ``torch.set_num_threads``)."""
    global _THREADS, _POOL
    if int(n) < 1:
        raise ValueError(f"set_num_threads needs n >= 1, received {n}")
    _THREADS = int(n)
    if _POOL is not None:
        _POOL.shutdown()
        _POOL = None


def _split(fn, n: int, nbytes: int) -> None:
    """Run ``fn(lo, hi)`` over [0, n) in ``num_threads()`` contiguous pieces, in parallel
    (in the caller alone when ``nbytes`` is small or there is one thread)."""
    global _POOL
    k = min(num_threads(), n)
    if k <= 1 or nbytes < _PARALLEL_MIN_BYTES:
        fn(0, n)
        return
    if _POOL is None:
        from concurrent.futures import ThreadPoolExecutor
        _POOL = ThreadPoolExecutor(num_threads() - 1, thread_name_prefix="ugvlearn-nn")
    bounds = [n * i // k for i in range(k + 1)]
    futures = [_POOL.submit(fn, lo, hi) for lo, hi in zip(bounds[1:-1], bounds[2:])]
    fn(bounds[0], bounds[1])
    for f in futures:
        f.result()


def parallel_copyto(dst: np.ndarray, src: np.ndarray) -> None:
    """``np.copyto(dst, src)`` split along axis 0 (same shapes)."""
    _split(lambda lo, hi: np.copyto(dst[lo:hi], src[lo:hi]), dst.shape[0], dst.nbytes)


def _check(x: np.ndarray, shape: tuple, dtype, name: str) -> None:
    """Raise ``ValueError`` unless ``x`` has ``shape`` (``None`` = any size) and ``dtype``."""
    if not isinstance(x, np.ndarray):
        raise ValueError(f"{name}: expected a numpy array, received {type(x).__name__}")
    ok = x.ndim == len(shape) and all(s is None or s == d for s, d in zip(shape, x.shape))
    if not ok:
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ValueError(f"{name}: expected shape {want}, received {x.shape}")
    if dtype is not None and x.dtype != dtype:
        raise ValueError(f"{name}: expected dtype {np.dtype(dtype)}, received {x.dtype}")


def sigmoid(x: np.ndarray) -> np.ndarray:
    """Logistic function, written through tanh so it never overflows in float32."""
    return 0.5 * (1.0 + np.tanh(0.5 * x))


def _uniform(rng: np.random.Generator, bound: float, shape, dtype) -> np.ndarray:
    return rng.uniform(-bound, bound, size=shape).astype(dtype)


class Workspace:
    """Reusable memory for the big temporaries of the conv layers (patches, their gradients).

    A fresh 50 MB NumPy array costs milliseconds of page faults every time it is first written;
    reusing the same memory on the next pass avoids that. ``empty`` hands back an earlier array
    of the same shape and dtype *only if nothing else refers to it any more* (read from
    Python's reference count): a cache that is still alive, e.g. after two forward passes and
    no backward yet, keeps its buffer, and a new one is allocated. Results never depend on it;
    ``clear()`` just returns the memory.
    """

    def __init__(self):
        self._arrays: dict[tuple, list[np.ndarray]] = {}

    def empty(self, shape, dtype) -> np.ndarray:
        """An uninitialised array of ``shape`` and ``dtype`` that no one else is using."""
        key = (tuple(shape), np.dtype(dtype).str)
        pool = self._arrays.setdefault(key, [])
        for a in pool:
            # references: the pool's list, the loop variable, getrefcount's own argument
            if sys.getrefcount(a) <= 3:
                return a
        a = np.empty(shape, dtype)
        pool.append(a)
        return a

    def zeros(self, shape, dtype) -> np.ndarray:
        a = self.empty(shape, dtype)
        a.fill(0)
        return a

    def clear(self) -> None:
        self._arrays.clear()


#: The workspace the conv functions use; small arrays (< 256 KiB) are allocated directly.
WORKSPACE = Workspace()


def _scratch(shape, dtype, zero=False) -> np.ndarray:
    if np.prod(shape) * np.dtype(dtype).itemsize < 256 * 1024:
        return np.zeros(shape, dtype) if zero else np.empty(shape, dtype)
    return WORKSPACE.zeros(shape, dtype) if zero else WORKSPACE.empty(shape, dtype)


# ============================================================================ Linear


class LinearCache(NamedTuple):
    x: np.ndarray  # (N, in)
    W: np.ndarray  # (out, in)


def linear_forward(x, W, b):
    """y = x W^T + b.

    Args:
        x: (N, in).  W: (out, in).  b: (out,).
    Returns:
        y: (N, out), cache: LinearCache.
    """
    return x @ W.T + b, LinearCache(x, W)


def linear_backward(dy, cache: LinearCache, param_grads=True, input_grad=True):
    """Gradients of y = x W^T + b.

    Args:
        dy: (N, out) gradient of the loss w.r.t. y.
    Returns:
        dx: (N, in) (or None), grads: {"weight": (out, in), "bias": (out,)} (empty if not
        ``param_grads``).
    """
    dx = dy @ cache.W if input_grad else None
    grads = {"weight": dy.T @ cache.x, "bias": dy.sum(axis=0)} if param_grads else {}
    return dx, grads


# ============================================================================ ReLU, Tanh


class ActivationCache(NamedTuple):
    y: np.ndarray  # the activation's output, any shape


def relu_forward(x):
    """y = max(x, 0), elementwise. Returns y and ActivationCache(y)."""
    y = np.maximum(x, 0)
    return y, ActivationCache(y)


def relu_backward(dy, cache: ActivationCache):
    """dx = dy where y > 0, else 0. Returns (dx, {})."""
    return dy * (cache.y > 0), {}


def tanh_forward(x):
    """y = tanh(x). Returns y and ActivationCache(y)."""
    y = np.tanh(x)
    return y, ActivationCache(y)


def tanh_backward(dy, cache: ActivationCache):
    """dx = dy (1 - y^2). Returns (dx, {})."""
    return dy * (1 - cache.y * cache.y), {}


# ============================================================================ Conv2d


def conv_output_size(size: int, kernel: int, stride: int) -> int:
    """Output length of a valid (padding 0) convolution: floor((size - kernel) / stride) + 1."""
    return (size - kernel) // stride + 1


class Patches(NamedTuple):
    """The im2col matrix of a batch of images, made once and read by several conv layers of
    the same geometry (the SAC agent's five networks all start with the same convolution of
    the same observations). A ``Conv2d`` given a ``Patches`` instead of images skips im2col.

    Rows are in (n, p, q) order, so the patches of the first n images are the first rows:
    :meth:`first` slices them without a copy.
    """

    cols: np.ndarray  # (N*Ho*Wo, kh*kw*C), as im2col returns it
    x_shape: tuple  # the images' shape, in ``layout``
    kernel: int
    stride: int
    layout: str  # "NHWC" or "NCHW": the images' layout

    def first(self, n: int) -> "Patches":
        """The patches of images [0, n)."""
        N = self.x_shape[0]
        if not 0 < n <= N:
            raise ValueError(f"Patches.first: n must be in [1, {N}], received {n}")
        return self._replace(cols=self.cols[: len(self.cols) // N * n],
                             x_shape=(n, *self.x_shape[1:]))


class Conv2dCache(NamedTuple):
    cols: np.ndarray  # (N*Ho*Wo, K) image patches, K = kh*kw*C
    W: np.ndarray  # (O, C, kh, kw)
    x_shape: tuple  # input shape, in the input's layout
    stride: int
    layout: str  # "NHWC" or "NCHW": the input's layout (the output is NHWC either way)


# Patch order. From an NHWC input a patch is read in (kh, kw, C) order, from an NCHW input in
# (C, kh, kw) order: in both cases the innermost run of the copy is contiguous in memory. The
# weight matrix W_mat (K, O) is W's entries put in the same order.
_WEIGHT_AXES = {"NHWC": (2, 3, 1, 0), "NCHW": (1, 2, 3, 0)}  # W (O, C, kh, kw) -> (.., O)


def _spatial(x_shape, layout):
    """(N, C, H, W) of an input shape in either layout."""
    if layout == "NHWC":
        N, H, W, C = x_shape
    else:
        N, C, H, W = x_shape
    return N, C, H, W


def weight_matrix(W, layout="NHWC"):
    """Conv weight (O, C, kh, kw) -> W_mat (K, O), rows in the patch order of ``layout``."""
    return W.transpose(_WEIGHT_AXES[layout]).reshape(-1, W.shape[0])


def im2col(x, kh, kw, stride, layout="NHWC"):
    """Image patches, one row per output pixel.

    Args:
        x: (N, H, W, C) if layout is "NHWC", (N, C, H, W) if "NCHW".
    Returns:
        cols: (N*Ho*Wo, kh*kw*C), rows in (n, p, q) order, columns in (kh, kw, C) order for
        NHWC and (C, kh, kw) for NCHW. Built by one ``np.copyto`` from a strided view of
        ``x`` (no copy) into reusable workspace memory.

    The view: patch (n, p, q) entry (i, j, c) is x[n, p*s + i, q*s + j, c], so with x's byte
    strides (sN, sH, sW, sC) the array of all patches (N, Ho, Wo, kh, kw, C) has strides
    (sN, s*sH, s*sW, sH, sW, sC) over x's own memory (NCHW: inner axes (C, kh, kw)).
    """
    N, C, H, W = _spatial(x.shape, layout)
    Ho, Wo = conv_output_size(H, kh, stride), conv_output_size(W, kw, stride)
    if layout == "NHWC":
        sN, sH, sW, sC = x.strides
        inner, inner_strides = (kh, kw, C), (sH, sW, sC)
    else:
        sN, sC, sH, sW = x.strides
        inner, inner_strides = (C, kh, kw), (sC, sH, sW)
    win = as_strided(x, (N, Ho, Wo) + inner, (sN, stride * sH, stride * sW) + inner_strides,
                     writeable=False)
    cols = _scratch(win.shape, x.dtype)
    parallel_copyto(cols, win)
    return cols.reshape(N * Ho * Wo, kh * kw * C)


def col2im(dcols, x_shape, kh, kw, stride, layout="NHWC"):
    """Adjoint of :func:`im2col`: scatter-add patch gradients back onto the image.

    The textbook conv backward is ``dx = col2im(dy W_mat^T)``; ours computes the same dx with
    :func:`conv2d_input_grad`, which never builds that big patch-gradient matrix. This one is
    the reference (tests, tutorial 01).

    Args:
        dcols: (N*Ho*Wo, kh*kw*C), same column order as :func:`im2col`.
        x_shape: the input's shape, in ``layout``.
    Returns:
        dx: ``x_shape``. One strided block add per kernel offset (kh*kw adds in all).
    """
    N, C, H, W = _spatial(x_shape, layout)
    Ho, Wo = conv_output_size(H, kh, stride), conv_output_size(W, kw, stride)
    dx = np.zeros(x_shape, dtype=dcols.dtype)
    if layout == "NHWC":
        d = dcols.reshape(N, Ho, Wo, kh, kw, C)
    else:
        d = dcols.reshape(N, Ho, Wo, C, kh, kw).transpose(0, 3, 1, 2, 4, 5)  # (N, C, Ho, Wo, ..)
    for i in range(kh):
        rows = slice(i, i + stride * (Ho - 1) + 1, stride)
        for j in range(kw):
            cols = slice(j, j + stride * (Wo - 1) + 1, stride)
            if layout == "NHWC":
                dx[:, rows, cols] += d[:, :, :, i, j]
            else:
                dx[:, :, rows, cols] += d[..., i, j]
    return dx


def conv2d_gemm_forward(x, W, b, stride=1, layout="NHWC"):
    """Valid 2-D convolution (cross-correlation, as torch) as one GEMM; output NHWC.

    Args:
        x: (N, H, W, C) ("NHWC") or (N, C, H, W) ("NCHW").  W: (O, C, kh, kw) torch layout.
        b: (O,).  stride: int.
    Returns:
        y: (N, Ho, Wo, O), Ho = (H - kh) // stride + 1, cache: Conv2dCache.

    y[n, p, q, o] = b[o] + sum_{c, i, j} x[n, c, p*s + i, q*s + j] W[o, c, i, j]   (C1)
    computed as cols (N*Ho*Wo, K) @ W_mat (K, O): the GEMM's (N*Ho*Wo, O) output already is
    the NHWC input of the next convolution.

    ``x`` may also be a :class:`Patches` of this geometry: its im2col is then reused.
    """
    O, _, kh, kw = W.shape
    if isinstance(x, Patches):
        if (x.kernel, x.stride, x.layout) != (kh, stride, layout):
            raise ValueError(f"conv2d: patches for kernel {x.kernel}, stride {x.stride}, "
                             f"{x.layout}; the layer has kernel {kh}, stride {stride}, {layout}")
        cols, x_shape = x.cols, x.x_shape
    else:
        cols, x_shape = im2col(x, kh, kw, stride, layout), x.shape
    N, C, H, Wd = _spatial(x_shape, layout)
    Ho, Wo = conv_output_size(H, kh, stride), conv_output_size(Wd, kw, stride)
    y = np.matmul(cols, weight_matrix(W, layout), out=_scratch((cols.shape[0], O), cols.dtype))
    _split(lambda lo, hi: np.add(y[lo:hi], b, out=y[lo:hi]), y.shape[0], y.nbytes)
    return y.reshape(N, Ho, Wo, O), Conv2dCache(cols, W, x_shape, stride, layout)


def conv2d_gemm_backward(dy, cache: Conv2dCache, param_grads=True, input_grad=True):
    """Gradients of :func:`conv2d_gemm_forward`.

    Args:
        dy: (N, Ho, Wo, O).
    Returns:
        dx: the input's shape and layout (or None), grads: {"weight": (O, C, kh, kw),
        "bias": (O,)}: dW_mat = cols^T dy, and dx by :func:`conv2d_input_grad`.
    """
    O, C, kh, kw = cache.W.shape
    dy2 = dy.reshape(-1, O)  # (N*Ho*Wo, O)
    grads = {}
    if param_grads:
        dW_mat = cache.cols.T @ dy2  # (K, O)
        inverse = np.argsort(_WEIGHT_AXES[cache.layout])
        shape = [cache.W.shape[a] for a in _WEIGHT_AXES[cache.layout]]
        grads = {"weight": dW_mat.reshape(shape).transpose(inverse), "bias": dy2.sum(axis=0)}
    dx = conv2d_input_grad(dy2, cache.W, cache.x_shape, cache.stride, cache.layout) \
        if input_grad else None
    return dx, grads


def conv2d_input_grad(dy2, W, x_shape, stride, layout="NHWC"):
    """dL/dx of a valid convolution: one small GEMM and one strided add per kernel offset,

        dx[n, p*s + i, q*s + j, :] += dy[n, p, q, :] @ W[:, :, i, j]      (adjoint of (C1))

    Args:
        dy2: (N*Ho*Wo, O) output gradient, rows in (n, p, q) order.  W: (O, C, kh, kw).
        x_shape: the input's shape in ``layout``.
    Returns:
        dx: ``x_shape``. Equals ``col2im(dy2 @ W_mat^T)`` without building that
        (N*Ho*Wo, kh*kw*C) patch gradient: less memory, and contiguous sources for the adds.
    """
    N, C, H, Wd = _spatial(x_shape, layout)
    O, _, kh, kw = W.shape
    Ho, Wo = conv_output_size(H, kh, stride), conv_output_size(Wd, kw, stride)
    W_k = np.ascontiguousarray(W.transpose(2, 3, 0, 1))  # (kh, kw, O, C)
    dx = _scratch(x_shape, dy2.dtype, zero=True)
    g = _scratch((dy2.shape[0], C), dy2.dtype)
    g4 = g.reshape(N, Ho, Wo, C)
    if layout == "NCHW":
        g4 = g4.transpose(0, 3, 1, 2)  # (N, C, Ho, Wo) view
    for i in range(kh):
        rows = slice(i, i + stride * (Ho - 1) + 1, stride)
        for j in range(kw):
            cols = slice(j, j + stride * (Wo - 1) + 1, stride)
            np.matmul(dy2, W_k[i, j], out=g)
            target = dx[:, rows, cols] if layout == "NHWC" else dx[:, :, rows, cols]

            def add(lo, hi, target=target):
                np.add(target[lo:hi], g4[lo:hi], out=target[lo:hi])

            _split(add, N, g.nbytes)
    return dx


def conv2d_forward(x, W, b, stride=1):
    """Valid 2-D convolution with torch's NCHW layout in and out.

    Args:
        x: (N, C, H, W).  W: (O, C, kh, kw).  b: (O,).
    Returns:
        y: (N, O, Ho, Wo), cache (for :func:`conv2d_backward`).
    """
    y, cache = conv2d_gemm_forward(x, W, b, stride, layout="NCHW")
    return np.ascontiguousarray(y.transpose(0, 3, 1, 2)), cache


def conv2d_backward(dy, cache: Conv2dCache, param_grads=True, input_grad=True):
    """Gradients of :func:`conv2d_forward`. dy: (N, O, Ho, Wo) -> dx: (N, C, H, W), grads."""
    return conv2d_gemm_backward(np.ascontiguousarray(dy.transpose(0, 2, 3, 1)), cache,
                                param_grads, input_grad)


def conv2d_forward_naive(x, W, b, stride=1):
    """The definition, with loops: x (N, C, H, W), W (O, C, kh, kw), b (O,) -> (N, O, Ho, Wo).

    Slow; for tests and for reading.
    """
    N, C, H, Wd = x.shape
    O, _, kh, kw = W.shape
    Ho, Wo = conv_output_size(H, kh, stride), conv_output_size(Wd, kw, stride)
    y = np.empty((N, O, Ho, Wo), dtype=x.dtype)
    for n in range(N):
        for o in range(O):
            for p in range(Ho):
                for q in range(Wo):
                    patch = x[n, :, p * stride:p * stride + kh, q * stride:q * stride + kw]
                    y[n, o, p, q] = np.sum(patch * W[o]) + b[o]
    return y


# ============================================================================ GRU
#
# One step, gate order (r, z, n) as torch.nn.GRU:
#   (G1) r = sigmoid(W_ir x + b_ir + W_hr h + b_hr)
#   (G2) z = sigmoid(W_iz x + b_iz + W_hz h + b_hz)
#   (G3) n = tanh(W_in x + b_in + r * (W_hn h + b_hn))
#   (G4) h' = (1 - z) * n + z * h
# Episode resets: where starts[t, b] is True the hidden state is zeroed *before* step t.


class GRUCache(NamedTuple):
    x: np.ndarray  # (T, B, I) inputs
    h_prev: np.ndarray  # (T, B, H) hidden state entering each step, after resets
    r: np.ndarray  # (T, B, H) reset gate
    z: np.ndarray  # (T, B, H) update gate
    n: np.ndarray  # (T, B, H) candidate state
    hn: np.ndarray  # (T, B, H) W_hn h + b_hn, the recurrent part inside n
    keep: np.ndarray  # (T, B, 1) 0 where the hidden state was reset before the step, else 1
    W_ih: np.ndarray  # (3H, I)
    W_hh: np.ndarray  # (3H, H)


def gru_forward(x, h0, starts, W_ih, W_hh, b_ih, b_hh):
    """A 1-layer GRU over a whole sequence, with episode resets.

    Args:
        x: (T, B, I) inputs, time-major.  h0: (B, H) hidden state before step 0.
        starts: (T, B) bool, True where an episode begins (hidden zeroed before that step).
        W_ih: (3H, I), W_hh: (3H, H), b_ih: (3H,), b_hh: (3H,), gate order (r, z, n).
    Returns:
        hs: (T, B, H), the hidden state after every step (hs[-1] is the final state),
        cache: GRUCache.
    """
    T, B, _ = x.shape
    H = h0.shape[1]
    # input projections of all steps in one GEMM: (T*B, I) @ (I, 3H)
    gi = (x.reshape(T * B, -1) @ W_ih.T + b_ih).reshape(T, B, 3 * H)
    keep = (~np.asarray(starts, dtype=bool)).astype(x.dtype)[:, :, None]
    hs = np.empty((T, B, H), dtype=x.dtype)
    h_prev, r, z, n, hn = (np.empty_like(hs) for _ in range(5))
    h = h0
    for t in range(T):
        h = h * keep[t]
        h_prev[t] = h
        gh = h @ W_hh.T + b_hh  # (B, 3H)
        r[t] = sigmoid(gi[t, :, :H] + gh[:, :H])  # (G1)
        z[t] = sigmoid(gi[t, :, H:2 * H] + gh[:, H:2 * H])  # (G2)
        hn[t] = gh[:, 2 * H:]
        n[t] = np.tanh(gi[t, :, 2 * H:] + r[t] * hn[t])  # (G3)
        h = (1 - z[t]) * n[t] + z[t] * h  # (G4)
        hs[t] = h
    return hs, GRUCache(x, h_prev, r, z, n, hn, keep, W_ih, W_hh)


def gru_backward(dhs, cache: GRUCache, param_grads=True, input_grad=True):
    """Backpropagation through time for :func:`gru_forward`, through the resets.

    Args:
        dhs: (T, B, H), gradient of the loss w.r.t. every output hidden state (zeros where a
            step's output is unused; put the gradient of a final state in dhs[-1]).
    Returns:
        dx: (T, B, I) or None, dh0: (B, H) (zero for rows reset at step 0),
        grads: {"weight_ih", "weight_hh", "bias_ih", "bias_hh"}.
    """
    x, h_prev, r, z, n, hn, keep, W_ih, W_hh = cache
    T, B, H = dhs.shape
    dgi = np.empty((T, B, 3 * H), dtype=dhs.dtype)  # grads of the input pre-activations
    dgh = np.empty((T, B, 3 * H), dtype=dhs.dtype)  # grads of the recurrent pre-activations
    dh_next = np.zeros((B, H), dtype=dhs.dtype)
    for t in reversed(range(T)):
        dh = dhs[t] + dh_next
        dn = dh * (1 - z[t])  # (G4)
        dz = dh * (h_prev[t] - n[t])
        da_n = dn * (1 - n[t] * n[t])  # (G3) through tanh
        da_r = da_n * hn[t] * r[t] * (1 - r[t])  # (G1) through r * hn and the sigmoid
        da_z = dz * z[t] * (1 - z[t])  # (G2)
        dgi[t, :, :H], dgi[t, :, H:2 * H], dgi[t, :, 2 * H:] = da_r, da_z, da_n
        dgh[t, :, :H], dgh[t, :, H:2 * H], dgh[t, :, 2 * H:] = da_r, da_z, da_n * r[t]
        dh_prev = dh * z[t] + dgh[t] @ W_hh
        dh_next = dh_prev * keep[t]  # no gradient flows through a reset
    grads = {}
    if param_grads:
        dgi2, dgh2 = dgi.reshape(T * B, 3 * H), dgh.reshape(T * B, 3 * H)
        grads = {"weight_ih": dgi2.T @ x.reshape(T * B, -1),
                 "weight_hh": dgh2.T @ h_prev.reshape(T * B, H),
                 "bias_ih": dgi2.sum(axis=0), "bias_hh": dgh2.sum(axis=0)}
    dx = (dgi.reshape(T * B, 3 * H) @ W_ih).reshape(x.shape) if input_grad else None
    return dx, dh_next, grads


def gru_forward_naive(x, h0, starts, W_ih, W_hh, b_ih, b_hh):
    """Step-by-step GRU straight from (G1)-(G4), one sample and one gate at a time.

    Same arguments and first output as :func:`gru_forward`; slow, for tests and for reading.
    """
    T, B, _ = x.shape
    H = h0.shape[1]
    Wir, Wiz, Win = W_ih[:H], W_ih[H:2 * H], W_ih[2 * H:]
    Whr, Whz, Whn = W_hh[:H], W_hh[H:2 * H], W_hh[2 * H:]
    bir, biz, bin_ = b_ih[:H], b_ih[H:2 * H], b_ih[2 * H:]
    bhr, bhz, bhn = b_hh[:H], b_hh[H:2 * H], b_hh[2 * H:]
    hs = np.empty((T, B, H), dtype=x.dtype)
    for b in range(B):
        h = h0[b]
        for t in range(T):
            if starts[t, b]:
                h = np.zeros_like(h)
            xt = x[t, b]
            r = 1 / (1 + np.exp(-(Wir @ xt + bir + Whr @ h + bhr)))
            z = 1 / (1 + np.exp(-(Wiz @ xt + biz + Whz @ h + bhz)))
            n = np.tanh(Win @ xt + bin_ + r * (Whn @ h + bhn))
            h = (1 - z) * n + z * h
            hs[t, b] = h
    return hs


# ============================================================================ modules


class Module:
    """Base class: a ``params`` dict, a ``grads`` dict with the same keys, and state I/O."""

    params: dict
    grads: dict

    def zero_grad(self) -> None:
        """Set every gradient to zero (backward accumulates)."""
        for g in self.grads.values():
            g.fill(0)

    def _accumulate(self, grads: dict) -> None:
        for k, g in grads.items():
            self.grads[k] += g

    def state_dict(self) -> dict:
        """A copy of every parameter, keyed like torch's ``state_dict``."""
        return {k: v.copy() for k, v in self.params.items()}

    def load_state_dict(self, state: dict) -> None:
        """Copy ``state`` into the parameters, in place. Every key must be present and match.

        Raises ``ValueError`` on a missing or unexpected key or a shape mismatch; nothing is
        changed in that case.
        """
        missing = sorted(set(self.params) - set(state))
        unexpected = sorted(set(state) - set(self.params))
        if missing or unexpected:
            raise ValueError(f"state dict mismatch: missing keys {missing}, "
                             f"unexpected keys {unexpected}")
        for k, v in self.params.items():
            if np.shape(state[k]) != v.shape:
                raise ValueError(f"state dict: '{k}' has shape {np.shape(state[k])}, "
                                 f"the module expects {v.shape}")
        for k, v in self.params.items():
            v[...] = state[k]

    @property
    def dtype(self):
        return next(iter(self.params.values())).dtype if self.params else None

    def num_params(self) -> int:
        return sum(v.size for v in self.params.values())


def _zeros_like_params(params: dict) -> dict:
    return {k: np.zeros_like(v) for k, v in params.items()}


class Linear(Module):
    """Fully connected layer y = x W^T + b; x (N, in) -> y (N, out).

    Initialised as torch: W, b ~ U(-1/sqrt(in), 1/sqrt(in)).
    """

    def __init__(self, in_features: int, out_features: int, *, rng: np.random.Generator,
                 dtype=np.float32):
        bound = 1 / np.sqrt(in_features)
        self.in_features, self.out_features = in_features, out_features
        self.params = {"weight": _uniform(rng, bound, (out_features, in_features), dtype),
                       "bias": _uniform(rng, bound, (out_features,), dtype)}
        self.grads = _zeros_like_params(self.params)

    def forward(self, x):
        _check(x, (None, self.in_features), self.dtype, "Linear input")
        return linear_forward(x, self.params["weight"], self.params["bias"])

    def backward(self, dy, cache, param_grads=True, input_grad=True):
        dx, grads = linear_backward(dy, cache, param_grads, input_grad)
        self._accumulate(grads)
        return dx

    def __repr__(self):
        return f"Linear({self.in_features}, {self.out_features})"


class Conv2d(Module):
    """2-D convolution, padding 0, torch weight layout (out_ch, in_ch, kh, kw).

    ``layout`` names the input and output layouts:
      "NCHW" (default): x (N, C, H, W) -> y (N, O, Ho, Wo), exactly as torch;
      "NHWC": x (N, H, W, C) -> y (N, Ho, Wo, O), the fast internal path;
      "NCHW->NHWC": x (N, C, H, W) -> y (N, Ho, Wo, O), the first layer of a fast stack.
    The two fast layouts also take a :class:`Patches` of x (``patches(x)``) in place of x.
    Initialised as torch: W, b ~ U(+-1/sqrt(C*kh*kw)).
    """

    LAYOUTS = ("NCHW", "NHWC", "NCHW->NHWC")

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1,
                 *, rng: np.random.Generator, dtype=np.float32, layout: str = "NCHW"):
        if layout not in self.LAYOUTS:
            raise ValueError(f"layout must be one of {self.LAYOUTS}, received {layout!r}")
        k = kernel_size
        bound = 1 / np.sqrt(in_channels * k * k)
        self.in_channels, self.out_channels, self.kernel_size, self.stride = \
            in_channels, out_channels, k, stride
        self.layout = layout
        self.params = {"weight": _uniform(rng, bound, (out_channels, in_channels, k, k), dtype),
                       "bias": _uniform(rng, bound, (out_channels,), dtype)}
        self.grads = _zeros_like_params(self.params)

    @property
    def input_layout(self) -> str:
        return "NHWC" if self.layout == "NHWC" else "NCHW"

    def patches(self, x) -> Patches:
        """im2col of ``x`` for this layer, to pass to ``forward`` (of this or any layer of the
        same kernel, stride and layout) in place of ``x``."""
        k, layout = self.kernel_size, self.input_layout
        return Patches(im2col(x, k, k, self.stride, layout), x.shape, k, self.stride, layout)

    def forward(self, x):
        c = self.in_channels
        if isinstance(x, Patches):
            if self.layout == "NCHW":
                raise ValueError("Conv2d: the reference NCHW layer does not take Patches")
            channels = _spatial(x.x_shape, x.layout)[1]
            if channels != c:
                raise ValueError(f"Conv2d: patches of {channels}-channel images, the layer "
                                 f"takes {c}")
            _check(x.cols, (None, None), self.dtype, "Conv2d patches (N*Ho*Wo, kh*kw*C)")
            return conv2d_gemm_forward(x, self.params["weight"], self.params["bias"],
                                       self.stride, self.input_layout)
        if self.layout == "NHWC":
            _check(x, (None, None, None, c), self.dtype, "Conv2d input (N, H, W, C)")
            return conv2d_gemm_forward(x, self.params["weight"], self.params["bias"],
                                       self.stride, "NHWC")
        _check(x, (None, c, None, None), self.dtype, "Conv2d input (N, C, H, W)")
        if self.layout == "NCHW":
            return conv2d_forward(x, self.params["weight"], self.params["bias"], self.stride)
        return conv2d_gemm_forward(x, self.params["weight"], self.params["bias"], self.stride,
                                   "NCHW")

    def backward(self, dy, cache, param_grads=True, input_grad=True):
        f = conv2d_backward if self.layout == "NCHW" else conv2d_gemm_backward
        dx, grads = f(dy, cache, param_grads, input_grad)
        self._accumulate(grads)
        return dx

    def __repr__(self):
        return (f"Conv2d({self.in_channels}, {self.out_channels}, k={self.kernel_size}, "
                f"s={self.stride}, {self.layout})")


class _Stateless(Module):
    """A layer without parameters."""

    def __init__(self):
        self.params, self.grads = {}, {}

    def __repr__(self):
        return f"{type(self).__name__}()"


class ReLU(_Stateless):
    """y = max(x, 0), any shape.

    ``inplace=True`` (as torch's): forward overwrites its input with y, and backward
    overwrites the incoming dy with dx, saving two large temporaries per layer. Use it only
    where nothing else reads those arrays (true inside ``Sequential`` after Linear or Conv2d,
    whose caches keep their own inputs, not their outputs).
    """

    def __init__(self, inplace: bool = False):
        super().__init__()
        self.inplace = inplace

    def forward(self, x):
        if not self.inplace:
            return relu_forward(x)
        _split(lambda lo, hi: np.maximum(x[lo:hi], 0, out=x[lo:hi]), len(x), x.nbytes)
        return x, ActivationCache(x)

    def backward(self, dy, cache, param_grads=True, input_grad=True):
        if not input_grad:
            return None
        if not self.inplace:
            return relu_backward(dy, cache)[0]
        y = cache.y
        _split(lambda lo, hi: np.multiply(dy[lo:hi], y[lo:hi] > 0, out=dy[lo:hi]), len(dy),
               dy.nbytes)
        return dy

    def __repr__(self):
        return f"ReLU(inplace={self.inplace})"


class Tanh(_Stateless):
    """y = tanh(x), any shape."""

    def forward(self, x):
        return tanh_forward(x)

    def backward(self, dy, cache, param_grads=True, input_grad=True):
        return tanh_backward(dy, cache)[0] if input_grad else None


class Flatten(_Stateless):
    """(N, d1, d2, ...) -> (N, d1*d2*...), in C order (as torch's flatten on NCHW)."""

    def forward(self, x):
        return x.reshape(x.shape[0], -1), x.shape

    def backward(self, dy, cache, param_grads=True, input_grad=True):
        return dy.reshape(cache) if input_grad else None


class ToNHWC(_Stateless):
    """Explicit layout change (N, C, H, W) -> (N, H, W, C), contiguous."""

    def forward(self, x):
        N, C, H, W = x.shape
        y = _scratch((N, H, W, C), x.dtype)
        np.copyto(y, x.transpose(0, 2, 3, 1))
        return y, None

    def backward(self, dy, cache, param_grads=True, input_grad=True):
        return np.ascontiguousarray(dy.transpose(0, 3, 1, 2)) if input_grad else None


class ToNCHW(_Stateless):
    """Explicit layout change (N, H, W, C) -> (N, C, H, W), so a following ``Flatten`` orders
    features exactly as torch does and Linear weights can be exchanged with torch."""

    def forward(self, x):
        return np.ascontiguousarray(x.transpose(0, 3, 1, 2)), None

    def backward(self, dy, cache, param_grads=True, input_grad=True):
        return np.ascontiguousarray(dy.transpose(0, 2, 3, 1)) if input_grad else None


class Sequential(Module):
    """Layers applied in order. ``params``/``grads`` keys are ``"<index>.<name>"`` (torch's
    ``nn.Sequential`` naming) and refer to the layers' own arrays.

    An empty ``Sequential()`` is the identity.
    """

    def __init__(self, *layers: Module):
        self.layers = list(layers)
        self.params = {f"{i}.{k}": v for i, m in enumerate(self.layers)
                       for k, v in m.params.items()}
        self.grads = {f"{i}.{k}": v for i, m in enumerate(self.layers)
                      for k, v in m.grads.items()}

    def forward(self, x):
        """x -> (y, caches): caches is the list of each layer's cache."""
        caches = []
        for m in self.layers:
            x, c = m.forward(x)
            caches.append(c)
        return x, caches

    def backward(self, dy, caches, param_grads=True, input_grad=True):
        """Backward through every layer in reverse; returns dx (or None if not input_grad).

        With ``input_grad=False`` the layers before the first one with parameters are skipped
        and that layer computes no input gradient (e.g. no dx for the first convolution).
        """
        first = 0
        if not input_grad:
            first = next((i for i, m in enumerate(self.layers) if m.params), len(self.layers))
            if not param_grads:
                return None
        for i in reversed(range(first, len(self.layers))):
            need_dx = input_grad or i > first
            dy = self.layers[i].backward(dy, caches[i], param_grads, need_dx)
        return dy if input_grad else None

    def __repr__(self):
        return "Sequential(\n" + "".join(f"  ({i}) {m!r}\n" for i, m in enumerate(self.layers)) \
            + ")"


class GRU(Module):
    """1-layer GRU over time-major sequences, torch layout and gate order (r, z, n).

    ``forward(x (T, B, I), h0 (B, H), starts (T, B) bool) -> (hs (T, B, H), cache)``.
    ``backward(dhs (T, B, H), cache) -> (dx (T, B, I), dh0 (B, H))``.
    Initialised as torch: every weight and bias ~ U(-1/sqrt(H), 1/sqrt(H)).
    """

    def __init__(self, input_size: int, hidden_size: int, *, rng: np.random.Generator,
                 dtype=np.float32):
        bound = 1 / np.sqrt(hidden_size)
        I, H = input_size, hidden_size
        self.input_size, self.hidden_size = I, H
        self.params = {"weight_ih": _uniform(rng, bound, (3 * H, I), dtype),
                       "weight_hh": _uniform(rng, bound, (3 * H, H), dtype),
                       "bias_ih": _uniform(rng, bound, (3 * H,), dtype),
                       "bias_hh": _uniform(rng, bound, (3 * H,), dtype)}
        self.grads = _zeros_like_params(self.params)

    def initial_state(self, batch: int) -> np.ndarray:
        """Zero hidden state (B, H)."""
        return np.zeros((batch, self.hidden_size), dtype=self.dtype)

    def forward(self, x, h0=None, starts=None):
        _check(x, (None, None, self.input_size), self.dtype, "GRU input (T, B, I)")
        T, B, _ = x.shape
        h0 = self.initial_state(B) if h0 is None else h0
        _check(h0, (B, self.hidden_size), self.dtype, "GRU h0 (B, H)")
        starts = np.zeros((T, B), dtype=bool) if starts is None else np.asarray(starts)
        if starts.shape != (T, B):
            raise ValueError(f"GRU starts: expected shape ({T}, {B}), received {starts.shape}")
        p = self.params
        return gru_forward(x, h0, starts, p["weight_ih"], p["weight_hh"], p["bias_ih"],
                           p["bias_hh"])

    def backward(self, dhs, cache, param_grads=True, input_grad=True):
        dx, dh0, grads = gru_backward(dhs, cache, param_grads, input_grad)
        self._accumulate(grads)
        return dx, dh0

    def __repr__(self):
        return f"GRU({self.input_size}, {self.hidden_size})"


class RecurrentNetCache(NamedTuple):
    T: int
    B: int
    enc: list  # encoder caches
    n_feat: int  # width of the encoder's output (the extra input follows it)
    pre: list  # pre-GRU caches
    gru: GRUCache | None
    head: list  # head caches


class RecurrentNet(Module):
    """encoder -> [concat extra] -> pre -> GRU -> head, over (T, B) sequences of observations.

    The shape of the paper's actor (Table 3) and critics: a convolutional ``encoder`` applied to
    every observation, an optional ``extra`` input (the critic's action) concatenated to its
    features, fully connected ``pre`` layers, a GRU carrying memory through time, and fully
    connected ``head`` layers. ``gru=None`` gives a feed-forward net (T is then just one more
    batch axis). Every part is a ``Sequential`` (possibly empty) or a ``GRU``.

    Keys of ``params`` are ``"encoder.<...>"``, ``"pre.<...>"``, ``"gru.<...>"``, ``"head.<...>"``.
    """

    def __init__(self, encoder: Sequential, pre: Sequential, gru: GRU | None, head: Sequential):
        self.encoder, self.pre, self.gru, self.head = encoder, pre, gru, head
        parts = {"encoder": encoder, "pre": pre, "gru": gru, "head": head}
        self.params = {f"{name}.{k}": v for name, m in parts.items() if m is not None
                       for k, v in m.params.items()}
        self.grads = {f"{name}.{k}": v for name, m in parts.items() if m is not None
                      for k, v in m.grads.items()}

    @property
    def hidden_size(self) -> int:
        return 0 if self.gru is None else self.gru.hidden_size

    def initial_state(self, batch: int) -> np.ndarray | None:
        """Zero hidden state (B, H), or None for a feed-forward net."""
        return None if self.gru is None else self.gru.initial_state(batch)

    def input_patches(self, obs) -> Patches | None:
        """The first convolution's im2col of obs (T, B, *obs_shape): a :class:`Patches` with
        cols (T*B*Ho*Wo, kh*kw*C), to share with other nets that start with the same
        convolution (``forward(obs, patches=...)``); None when the encoder does not start
        with a fast (NHWC-output) convolution."""
        first = self.encoder.layers[0] if self.encoder.layers else None
        if not isinstance(first, Conv2d) or first.layout == "NCHW":
            return None
        return first.patches(obs.reshape(-1, *obs.shape[2:]))

    def forward(self, obs, h0=None, starts=None, extra=None, patches=None):
        """Run the net over a batch of sequences.

        Args:
            obs: (T, B, *obs_shape).  h0: (B, H) or None (zeros).  starts: (T, B) bool or None.
            extra: (T, B, E) or None, concatenated to the encoder's features.
            patches: ``input_patches(obs)`` (of this or another net), or None: the first
                convolution then reads them instead of redoing im2col.
        Returns:
            out: (T, B, D), h_last: (B, H) (None without GRU), cache: RecurrentNetCache.
        """
        if obs.ndim < 3:
            raise ValueError(f"RecurrentNet obs: expected (T, B, *obs_shape), received "
                             f"shape {obs.shape}")
        T, B = obs.shape[:2]
        x = obs.reshape(T * B, *obs.shape[2:])
        if patches is not None and patches.x_shape != x.shape:
            raise ValueError(f"RecurrentNet patches: made from images {patches.x_shape}, "
                             f"obs holds {x.shape}")
        f, c_enc = self.encoder.forward(x if patches is None else patches)
        n_feat = f.shape[1]
        if extra is not None:
            _check(extra, (T, B, None), f.dtype, "RecurrentNet extra (T, B, E)")
            f = np.concatenate([f, extra.reshape(T * B, -1)], axis=1)
        p, c_pre = self.pre.forward(f)
        c_gru, h_last = None, None
        if self.gru is not None:
            hs, c_gru = self.gru.forward(p.reshape(T, B, -1), h0, starts)
            h_last = hs[-1]
            p = hs.reshape(T * B, -1)
        out, c_head = self.head.forward(p)
        return out.reshape(T, B, -1), h_last, RecurrentNetCache(T, B, c_enc, n_feat, c_pre,
                                                                c_gru, c_head)

    def backward(self, dout, cache: RecurrentNetCache, param_grads=True):
        """Backpropagate dout (T, B, D); accumulate parameter grads (if ``param_grads``).

        Returns:
            d_extra: (T, B, E), the gradient w.r.t. the ``extra`` input, or None without one.
            No gradient is computed for the observations (nor for the encoder when
            ``param_grads=False``, since the extra input does not pass through it).
        """
        T, B = cache.T, cache.B
        d = self.head.backward(dout.reshape(T * B, -1), cache.head, param_grads)
        if self.gru is not None:
            d, _ = self.gru.backward(d.reshape(T, B, -1), cache.gru, param_grads)
            d = d.reshape(T * B, -1)
        d = self.pre.backward(d, cache.pre, param_grads)
        has_extra = d.shape[1] > cache.n_feat
        if param_grads and self.encoder.params:
            self.encoder.backward(np.ascontiguousarray(d[:, :cache.n_feat]), cache.enc,
                                  param_grads=True, input_grad=False)
        return d[:, cache.n_feat:].reshape(T, B, -1) if has_extra else None


# ============================================================================ builders


def conv_gru_net(obs_shape=(2, 84, 84), out_dim=2, *, rng: np.random.Generator,
                 extra_dim=0, channels=(32, 64, 64), kernels=(8, 4, 3), strides=(4, 2, 1),
                 fc=(512, 256), hidden=512, head=(256, 128), final_tanh=False,
                 dtype=np.float32) -> RecurrentNet:
    """The paper's network family (Table 3), with every size a parameter.

    obs (T, B, C, H, W) -> [Conv + ReLU] x len(channels) (NHWC inside) -> ToNCHW -> Flatten
    -> [concat extra (E)] -> [Linear + ReLU] x len(fc) -> GRU(fc[-1] -> hidden) (``hidden=0``:
    none) -> [Linear + ReLU] x len(head) -> Linear(-> out_dim) [-> Tanh].
    """
    C, H, W = obs_shape
    conv, c_in = [], C
    for i, (c_out, k, s) in enumerate(zip(channels, kernels, strides)):
        layout = "NCHW->NHWC" if i == 0 else "NHWC"
        conv += [Conv2d(c_in, c_out, k, s, rng=rng, dtype=dtype, layout=layout),
                 ReLU(inplace=True)]
        c_in, H, W = c_out, conv_output_size(H, k, s), conv_output_size(W, k, s)
        if H < 1 or W < 1:
            raise ValueError(f"observation {obs_shape} is too small for the conv stack")
    encoder = Sequential(*conv, ToNCHW(), Flatten())
    return _mlp_gru(c_in * H * W + extra_dim, fc, hidden, head, out_dim, final_tanh, rng,
                    dtype, encoder)


def mlp_net(in_dim, out_dim, *, rng: np.random.Generator, extra_dim=0, fc=(256, 256),
            hidden=0, head=(), final_tanh=False, dtype=np.float32) -> RecurrentNet:
    """A fully connected net on flat observations (T, B, in_dim), optionally with a GRU."""
    return _mlp_gru(in_dim + extra_dim, fc, hidden, head, out_dim, final_tanh, rng, dtype,
                    Sequential())


def _mlp_gru(n_in, fc, hidden, head, out_dim, final_tanh, rng, dtype, encoder):
    pre = []
    for n in fc:
        pre += [Linear(n_in, n, rng=rng, dtype=dtype), ReLU(inplace=True)]
        n_in = n
    gru = None
    if hidden:
        gru, n_in = GRU(n_in, hidden, rng=rng, dtype=dtype), hidden
    post = []
    for n in head:
        post += [Linear(n_in, n, rng=rng, dtype=dtype), ReLU(inplace=True)]
        n_in = n
    post.append(Linear(n_in, out_dim, rng=rng, dtype=dtype))
    if final_tanh:
        post.append(Tanh())
    return RecurrentNet(encoder, Sequential(*pre), gru, Sequential(*post))


def paper_actor(out_dim: int = 2, *, rng: np.random.Generator, extra_dim: int = 0,
                final_tanh: bool = True, dtype=np.float32) -> RecurrentNet:
    """The actor of the paper's Table 3, exactly:

    Conv(2->32, k8, s4)+ReLU, Conv(32->64, k4, s2)+ReLU, Conv(64->64, k3, s1)+ReLU, Flatten
    (64*7*7 = 3136), Linear 3136->512 +ReLU, 512->256 +ReLU, GRU(256 -> 512), Linear 512->256
    +ReLU, 256->128 +ReLU, 128->out_dim (+Tanh). ``extra_dim`` > 0 appends an extra input to
    the 3136 features (a critic's action); a SAC actor uses out_dim = 2*dim(A) and no Tanh
    (the squashing is the policy's).
    """
    return conv_gru_net((2, 84, 84), out_dim, rng=rng, extra_dim=extra_dim,
                        final_tanh=final_tanh, dtype=dtype)


# ============================================================================ Adam


class Adam:
    """Adam (Kingma & Ba 2015) with bias correction, updating ``params`` in place.

    One optimiser per module gives a per-module learning rate (the paper's actor 1e-3,
    critics 1e-4). The update is torch's ``optim.Adam`` (no weight decay), per parameter p
    with gradient g at step t:

        m <- b1 m + (1 - b1) g;    v <- b2 v + (1 - b2) g^2
        p <- p - lr / (1 - b1^t) * m / (sqrt(v) / sqrt(1 - b2^t) + eps)

    ``max_grad_norm``: if set, the gradients are first scaled so that their global L2 norm
    (over all parameters of this optimiser) is at most this value; ``step`` returns the norm
    before clipping.
    """

    def __init__(self, params: dict, grads: dict, lr: float = 1e-3, betas=(0.9, 0.999),
                 eps: float = 1e-8, max_grad_norm: float | None = None):
        if set(params) != set(grads):
            raise ValueError("Adam: params and grads must have the same keys")
        if not lr > 0:
            raise ValueError(f"Adam: lr must be positive, received {lr}")
        self.params, self.grads = params, grads
        self.lr, self.betas, self.eps, self.max_grad_norm = lr, betas, eps, max_grad_norm
        self.t = 0
        self.m = _zeros_like_params(params)
        self.v = _zeros_like_params(params)

    def step(self) -> float:
        """Apply one update from the current grads; returns the global grad norm (unclipped)."""
        norm = float(np.sqrt(sum(float(np.vdot(g, g)) for g in self.grads.values())))
        scale = 1.0
        if self.max_grad_norm is not None and norm > self.max_grad_norm:
            scale = self.max_grad_norm / (norm + 1e-6)
        self.t += 1
        b1, b2 = self.betas
        step_size = self.lr / (1 - b1 ** self.t)
        root_c2 = np.sqrt(1 - b2 ** self.t)
        for k, p in self.params.items():
            g = self.grads[k] if scale == 1.0 else self.grads[k] * scale
            m, v = self.m[k], self.v[k]
            m *= b1
            m += (1 - b1) * g
            v *= b2
            v += (1 - b2) * g * g
            p -= (step_size * m / (np.sqrt(v) / root_c2 + self.eps)).astype(p.dtype)
        return norm

    def state_dict(self) -> dict:
        """Flat dict of arrays: ``t``, ``m.<key>``, ``v.<key>`` (savable with save_npz)."""
        out = {"t": np.array(self.t)}
        out.update({f"m.{k}": v.copy() for k, v in self.m.items()})
        out.update({f"v.{k}": v.copy() for k, v in self.v.items()})
        return out

    def load_state_dict(self, state: dict) -> None:
        need = {"t"} | {f"m.{k}" for k in self.m} | {f"v.{k}" for k in self.v}
        if set(state) != need:
            raise ValueError(f"Adam state mismatch: missing {sorted(need - set(state))}, "
                             f"unexpected {sorted(set(state) - need)}")
        for k in self.m:
            for name, buf in (("m", self.m[k]), ("v", self.v[k])):
                if np.shape(state[f"{name}.{k}"]) != buf.shape:
                    raise ValueError(f"Adam state: '{name}.{k}' has shape "
                                     f"{np.shape(state[f'{name}.{k}'])}, expected {buf.shape}")
        self.t = int(state["t"])
        for k in self.m:
            self.m[k][...] = state[f"m.{k}"]
            self.v[k][...] = state[f"v.{k}"]


# ============================================================================ save / load


def save_npz(path, arrays: dict) -> None:
    """Write a dict of arrays to ``path`` (.npz) atomically: a temp file, then a rename.

    A crash mid-write leaves any previous file at ``path`` intact.
    """
    path = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(suffix=".npz.tmp", dir=folder)
    try:
        with os.fdopen(fd, "wb") as f:
            np.savez(f, **{k: np.asarray(v) for k, v in arrays.items()})
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def load_npz(path) -> dict:
    """Read a dict of arrays written by :func:`save_npz` (``allow_pickle=False``).

    Raises ``ValueError`` naming the file if it is missing, truncated or not an .npz archive.
    """
    path = os.fspath(path)
    if not os.path.exists(path):
        raise ValueError(f"cannot load '{path}': no such file")
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise ValueError(f"cannot load '{path}': not a readable .npz archive ({e})") from e
