"""The SPIRIT autoencoder's arithmetic (design §7.3): numba kernels in one fixed order.

Every float result of fitting, encoding and scoring the autoencoder on the CPU comes from
these loops (numba, fastmath off: no FMA contraction, no reassociation), so it is the same
bits on any x86-64 CPU and thread count. The network is one flat float32 parameter vector
`theta`; layer l (sizes[l] inputs, sizes[l + 1] outputs) holds its weight as [in, out]
(row i: the weights out of input i) at w_off[l], then its bias at b_off[l]. Layers after the
first also keep a [out, in] copy in `mirror` at mi_off[l] (what backpropagation reads), which
`sync_mirror` rebuilds from theta after every Adam step. Activations: `tanh32` after layer l
where act[l] is 1.

Orders (every accumulator starts at +0.0 and is float32 unless said):

- A layer's output o for a row: sum over its inputs i ascending of x_i·W[i, o], then + bias[o],
  then tanh32 where act says. The first layer's inputs are the row's stored entries (sparse,
  ascending vocabulary position: zeros are not stored and would add nothing).
- Loss of a batch: float64 sum over its rows in batch order, then features ascending, of
  (x̂ − x)² (the difference float32, squared in float64); the batch's mean is that / (B·F).
- Output gradient: (x̂ − x) · float32(2 / (B·F)).
- Bias gradients: sum over the batch's rows in batch order. Weight gradients W[i, o]: the sum
  over rows in batch order of x_i·δ_o. The gradient into a layer's inputs: sum over outputs o
  ascending of δ_o·W[i, o], then · (1 − y·y) where a tanh made the input y.
- Adam (torch.optim.Adam's defaults: β1 0.9, β2 0.999, eps 1e-8; weight decay as L2 added to
  the gradient): per element g = grad (+ float32(wd)·p when wd ≠ 0); m = f32(β1)·m + f32(1 − β1)·g;
  v = f32(β2)·v + f32(1 − β2)·(g·g), in float32; then, in float64, with β^t the running float64
  products (one multiplication per step, no pow), p = f32(p − lr / (1 − β1^t) · m /
  (sqrt(v) / sqrt(1 − β2^t) + eps))), the step size times the quotient.
"""

from __future__ import annotations

import math

import numpy as np

from torchbc.kernels.base import _jit
from torchbc.kernels.tanh import tanh32

BETA1, BETA2, EPS = 0.9, 0.999, 1e-8
_GAMMA, _M1, _M2 = 0x9E3779B97F4A7C15, 0xBF58476D1CE4E5B9, 0x94D049BB133111EB


# ----------------------------------------------------------------------------- random initialisation


def _splitmix_uniform_py(state, out, bound):
    """out[j] = f32((2u − 1)·bound), u = the top 24 bits of SplitMix64's next output / 2²⁴ (state[0]
    advances as `torchbc.rng.SplitMix64`'s): uniform in [−bound, bound)."""
    g, m1, m2 = np.uint64(_GAMMA), np.uint64(_M1), np.uint64(_M2)
    s = state[0]
    for j in range(out.size):
        s = s + g
        z = (s ^ (s >> np.uint64(30))) * m1
        z = (z ^ (z >> np.uint64(27))) * m2
        z = z ^ (z >> np.uint64(31))
        u = np.float64(z >> np.uint64(40)) * (1.0 / 16777216.0)
        out[j] = np.float32((2.0 * u - 1.0) * bound)
    state[0] = s


splitmix_uniform = _jit(_splitmix_uniform_py)

# ----------------------------------------------------------------------------- input rows


def _finish_rows_py(indptr, pos, val):
    """Each row's entries (pos, float64 val) sorted by position (stable), duplicates summed in float64
    in that order, zeros dropped, rounded to float32: (indptr, pos, val float32), compacted."""
    n = indptr.size - 1
    out_ptr = np.zeros(n + 1, np.int64)
    out_pos = np.empty(pos.size, np.int64)
    out_val = np.empty(pos.size, np.float32)
    k = 0
    for r in range(n):
        lo, hi = indptr[r], indptr[r + 1]
        order = np.argsort(pos[lo:hi], kind="mergesort") + lo
        q = 0
        while q < order.size:
            p = pos[order[q]]
            acc = val[order[q]]
            q += 1
            while q < order.size and pos[order[q]] == p:
                acc = acc + val[order[q]]
                q += 1
            if acc != 0.0:
                out_pos[k] = p
                out_val[k] = np.float32(acc)
                k += 1
        out_ptr[r + 1] = k
    return out_ptr, out_pos[:k].copy(), out_val[:k].copy()


_finish_rows = _jit(_finish_rows_py)


def _vocab_rows_py(indptr, indices, data, lut):
    """CSR rows (float64, global features) → rows over the vocabulary: entries of features with
    lut[feature] ≥ 0 at that position, as `_finish_rows` leaves them."""
    n = indptr.size - 1
    ptr = np.zeros(n + 1, np.int64)
    pos = np.empty(indices.size, np.int64)
    val = np.empty(indices.size, np.float64)
    k = 0
    for r in range(n):
        for q in range(indptr[r], indptr[r + 1]):
            p = lut[indices[q]]
            if p >= 0:
                pos[k] = p
                val[k] = data[q]
                k += 1
        ptr[r + 1] = k
    return _finish_rows(ptr, pos[:k], val[:k])


vocab_rows = _jit(_vocab_rows_py)


def _local_rows_py(x, per_run, states, n_states, lut):
    """SPIRIT rows in a run-local layout (float32 [N, S_max·3], row r of run r // per_run, whose
    local state s is states[run, s], padding ≥ n_states) → rows over the vocabulary (as `vocab_rows`)."""
    n, width = x.shape
    count = 0
    for r in range(n):
        for j in range(width):
            if x[r, j] != 0:
                count += 1
    ptr = np.zeros(n + 1, np.int64)
    pos = np.empty(count, np.int64)
    val = np.empty(count, np.float64)
    k = 0
    for r in range(n):
        run = r // per_run
        for j in range(width):
            v = x[r, j]
            if v != 0:
                state = states[run, j // 3]
                if state < n_states:
                    p = lut[state * 3 + j % 3]
                    if p >= 0:
                        pos[k] = p
                        val[k] = np.float64(v)
                        k += 1
        ptr[r + 1] = k
    return _finish_rows(ptr, pos[:k], val[:k])


local_rows = _jit(_local_rows_py)

# ----------------------------------------------------------------------------- the network


def _forward_py(indptr, pos, val, rows, n_rows, theta, sizes, act, w_off, b_off, n_layers, acts, a_off):
    """Layers 0..n_layers−1 for rows[:n_rows]: row r's output of layer l at acts[a_off[l] + r·sizes[l+1]:]."""
    for r in range(n_rows):
        row = rows[r]
        for layer in range(n_layers):
            n_in, n_out = sizes[layer], sizes[layer + 1]
            out = acts[a_off[layer] + r * n_out : a_off[layer] + (r + 1) * n_out]
            out[:] = 0
            if layer == 0:
                for q in range(indptr[row], indptr[row + 1]):
                    s = val[q]
                    w = theta[w_off[0] + pos[q] * n_out : w_off[0] + (pos[q] + 1) * n_out]
                    for o in range(n_out):
                        out[o] = out[o] + s * w[o]
            else:
                x = acts[a_off[layer - 1] + r * n_in : a_off[layer - 1] + (r + 1) * n_in]
                for i in range(n_in):
                    s = x[i]
                    w = theta[w_off[layer] + i * n_out : w_off[layer] + (i + 1) * n_out]
                    for o in range(n_out):
                        out[o] = out[o] + s * w[o]
            b = theta[b_off[layer] : b_off[layer] + n_out]
            for o in range(n_out):
                out[o] = out[o] + b[o]
            if act[layer]:
                for o in range(n_out):
                    out[o] = tanh32(out[o])


_forward = _jit(_forward_py)


def _targets_py(indptr, pos, val, rows, n_rows, width, xb):
    """xb[r·width + p] = the rows' entries, dense (the reconstruction targets)."""
    xb[: n_rows * width] = 0
    for r in range(n_rows):
        row = rows[r]
        for q in range(indptr[row], indptr[row + 1]):
            xb[r * width + pos[q]] = val[q]


_targets = _jit(_targets_py)


def _sq_error_py(out, xb, count):
    """float64 sum over out[:count] in order of (out − xb)², each difference float32."""
    total = 0.0
    for j in range(count):
        d = np.float64(out[j] - xb[j])
        total = total + d * d
    return total


_sq_error = _jit(_sq_error_py)


def _backward_py(
    indptr, pos, val, rows, n_rows, theta, mirror, grad, sizes, act, w_off, b_off, mi_off, acts, a_off, xb, d0, d1
):
    """Every parameter's gradient of the batch's mean squared error into grad (zeroed first), after
    `_forward` of all layers; returns the batch's float64 squared-error sum."""
    last = sizes.size - 2
    width = sizes[last + 1]
    _targets(indptr, pos, val, rows, n_rows, width, xb)
    count = n_rows * width
    out = acts[a_off[last] : a_off[last] + count]
    loss = _sq_error(out, xb, count)
    scale = np.float32(2.0 / count)
    for j in range(count):
        d0[j] = (out[j] - xb[j]) * scale
    grad[:] = 0
    cur, prev = d0, d1
    one = np.float32(1.0)
    for layer in range(last, -1, -1):
        n_in, n_out = sizes[layer], sizes[layer + 1]
        gb = grad[b_off[layer] : b_off[layer] + n_out]
        for r in range(n_rows):
            d = cur[r * n_out : (r + 1) * n_out]
            for o in range(n_out):
                gb[o] = gb[o] + d[o]
        if layer == 0:
            for r in range(n_rows):
                d = cur[r * n_out : (r + 1) * n_out]
                row = rows[r]
                for q in range(indptr[row], indptr[row + 1]):
                    s = val[q]
                    g = grad[w_off[0] + pos[q] * n_out : w_off[0] + (pos[q] + 1) * n_out]
                    for o in range(n_out):
                        g[o] = g[o] + s * d[o]
            break
        x = acts[a_off[layer - 1] : a_off[layer - 1] + n_rows * n_in]
        for r in range(n_rows):
            d = cur[r * n_out : (r + 1) * n_out]
            for i in range(n_in):
                s = x[r * n_in + i]
                g = grad[w_off[layer] + i * n_out : w_off[layer] + (i + 1) * n_out]
                for o in range(n_out):
                    g[o] = g[o] + s * d[o]
        for r in range(n_rows):
            acc = prev[r * n_in : (r + 1) * n_in]
            acc[:] = 0
            for o in range(n_out):
                s = cur[r * n_out + o]
                w = mirror[mi_off[layer] + o * n_in : mi_off[layer] + (o + 1) * n_in]
                for i in range(n_in):
                    acc[i] = acc[i] + s * w[i]
            if act[layer - 1]:
                for i in range(n_in):
                    y = x[r * n_in + i]
                    acc[i] = acc[i] * (one - y * y)
        cur, prev = prev, cur
    return loss


_backward = _jit(_backward_py)


def _adam_py(theta, grad, m, v, lr, wd, powers):
    """One Adam step over every parameter (module docstring); powers: [β1^t, β2^t], advanced here."""
    powers[0] = powers[0] * BETA1
    powers[1] = powers[1] * BETA2
    step_size = lr / (1.0 - powers[0])
    bc2 = math.sqrt(1.0 - powers[1])
    b1, c1 = np.float32(BETA1), np.float32(1.0 - BETA1)
    b2, c2 = np.float32(BETA2), np.float32(1.0 - BETA2)
    wd32 = np.float32(wd)
    for j in range(theta.size):
        g = grad[j]
        if wd != 0.0:
            g = g + wd32 * theta[j]
        mj = b1 * m[j] + c1 * g
        vj = b2 * v[j] + c2 * (g * g)
        m[j] = mj
        v[j] = vj
        denom = math.sqrt(np.float64(vj)) / bc2 + EPS
        theta[j] = np.float32(np.float64(theta[j]) - step_size * (np.float64(mj) / denom))


_adam = _jit(_adam_py)


def _sync_mirror_py(theta, mirror, sizes, w_off, mi_off):
    """mirror's [out, in] copy of every layer after the first, from theta's [in, out]."""
    for layer in range(1, sizes.size - 1):
        n_in, n_out = sizes[layer], sizes[layer + 1]
        for i in range(n_in):
            for o in range(n_out):
                mirror[mi_off[layer] + o * n_in + i] = theta[w_off[layer] + i * n_out + o]


sync_mirror = _jit(_sync_mirror_py)


def _epoch_py(
    indptr, pos, val, order, batch, theta, mirror, grad, m, v, lr, wd, powers, steps,
    sizes, act, w_off, b_off, mi_off, acts, a_off, xb, d0, d1,
):  # fmt: skip
    """One epoch: Adam on the rows in `order`, `batch` at a time (the last batch may be smaller);
    steps[0] counts the steps. Returns the float64 sum over batches in order of (batch mean loss · B)."""
    n = order.size
    width = sizes[sizes.size - 1]
    total = 0.0
    n_layers = sizes.size - 1
    for lo in range(0, n, batch):
        rows = order[lo : min(lo + batch, n)]
        b = rows.size
        _forward(indptr, pos, val, rows, b, theta, sizes, act, w_off, b_off, n_layers, acts, a_off)
        loss = _backward(
            indptr, pos, val, rows, b, theta, mirror, grad, sizes, act, w_off, b_off, mi_off, acts, a_off, xb, d0, d1
        )
        total = total + loss / (b * width) * b
        _adam(theta, grad, m, v, lr, wd, powers)
        steps[0] += 1
        sync_mirror(theta, mirror, sizes, w_off, mi_off)
    return total


epoch = _jit(_epoch_py)


def _encode_py(indptr, pos, val, theta, sizes, act, w_off, b_off, n_layers, acts, a_off, chunk, out):
    """out[r] = layer n_layers−1's output of every row r, `chunk` rows at a time (rows are independent;
    acts holds `chunk` rows per layer)."""
    n = indptr.size - 1
    width = sizes[n_layers]
    rows = np.arange(n)
    for lo in range(0, n, chunk):
        b = min(chunk, n - lo)
        _forward(indptr, pos, val, rows[lo : lo + b], b, theta, sizes, act, w_off, b_off, n_layers, acts, a_off)
        res = acts[a_off[n_layers - 1] : a_off[n_layers - 1] + b * width]
        for j in range(b * width):
            out[lo * width + j] = res[j]


encode = _jit(_encode_py)


def _sq_error_rows_py(indptr, pos, val, theta, sizes, act, w_off, b_off, acts, a_off, chunk, xb):
    """float64 sum over every row in order, then its features ascending, of its squared reconstruction
    error, `chunk` rows at a time (acts and xb hold `chunk` rows)."""
    n = indptr.size - 1
    n_layers = sizes.size - 1
    width = sizes[n_layers]
    rows = np.arange(n)
    total = 0.0
    for lo in range(0, n, chunk):
        b = min(chunk, n - lo)
        part = rows[lo : lo + b]
        _forward(indptr, pos, val, part, b, theta, sizes, act, w_off, b_off, n_layers, acts, a_off)
        _targets(indptr, pos, val, part, b, width, xb)
        res = acts[a_off[n_layers - 1] : a_off[n_layers - 1] + b * width]
        for j in range(b * width):
            d = np.float64(res[j] - xb[j])
            total = total + d * d
    return total


sq_error_rows = _jit(_sq_error_rows_py)


def _tanh_into_py(src, dst):
    """dst[j] = tanh32(src[j]) (float32 arrays): the network's activation, for references and tests."""
    for j in range(src.size):
        dst[j] = tanh32(src[j])


tanh_into = _jit(_tanh_into_py)
