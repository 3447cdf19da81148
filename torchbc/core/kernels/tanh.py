"""torch.tanh's own float32 function, callable from compiled code: MKL's vmsTanh inside libtorch.

The DNN step's only non-IEEE-basic operation is tanh. ATen computes a float32 tanh on
the CPU with MKL's vector math (VML): `vmsTanh(n, a, y, VML_HA | VML_FTZDAZ_OFF |
VML_ERRMODE_IGNORE)` (ATen's vml.h), whose results depend on MKL's code path (they
change with MKL_CBWR, and differ from libm's and from Sleef's). A compiled loop can
therefore only give torch's floats by calling that same function: `vms_tanh` does,
through the symbol libtorch_cpu exports, so a whole stretch of rollout steps runs in
one kernel call instead of one call (and one `torch.tanh`) per step.

Nothing is assumed: `vml_tanh()` finds the symbol and compares the call with
`torch.tanh`, bit for bit, on every special value and a spread of finite ones at
every tail length, once per process; where either fails (a torch built without MKL,
another CPU capability, a future ATen) the step-by-step path with `torch.tanh` runs.
"""

from __future__ import annotations

import ctypes
import os

import numpy as np
import torch

from torchbc.core.kernels.base import _jit, _lock, _state, numba

_SYMBOL = "torchbc_vmsTanh"
VML_MODE = 0x2 | 0x140000 | 0x100  # VML_HA | VML_FTZDAZ_OFF | VML_ERRMODE_IGNORE, ATen's mode


def _find_vms_tanh() -> int:
    """The address of libtorch_cpu's vmsTanh (0 if it has none), registered for compiled code as _SYMBOL."""
    try:
        import llvmlite.binding as llvm

        lib = ctypes.CDLL(os.path.join(os.path.dirname(torch.__file__), "lib", "libtorch_cpu.so"))
        addr = ctypes.cast(lib.vmsTanh, ctypes.c_void_p).value or 0
    except (OSError, AttributeError, ImportError):
        return 0
    if addr:
        llvm.add_symbol(_SYMBOL, addr)
    return addr


_ADDRESS = _find_vms_tanh() if numba is not None else 0

if numba is not None:
    import llvmlite.ir as _ir
    from numba import types as _types
    from numba.core import cgutils as _cgutils
    from numba.extending import intrinsic as _intrinsic

    @_intrinsic
    def vms_tanh(typingctx, src, dst, n):
        """dst[:n] = tanh(src[:n]) (float32 arrays, contiguous) by vmsTanh in ATen's mode; n < 2**31."""
        sig = _types.void(src, dst, n)

        def codegen(context, builder, signature, args):
            fp = _ir.PointerType(_ir.FloatType())
            ptrs = [
                builder.bitcast(context.make_array(t)(context, builder, a).data, fp)
                for t, a in zip(signature.args[:2], args[:2])
            ]
            i32 = _ir.IntType(32)
            count = builder.trunc(args[2], i32) if args[2].type.width > 32 else builder.sext(args[2], i32)
            fnty = _ir.FunctionType(_ir.VoidType(), [i32, fp, fp, _ir.IntType(64)])
            fn = _cgutils.get_or_insert_function(builder.module, fnty, _SYMBOL)
            builder.call(fn, [count, *ptrs, _ir.Constant(_ir.IntType(64), VML_MODE)])
            return context.get_dummy_value()

        return sig, codegen

else:  # pragma: no cover - without numba nothing compiled calls it

    def vms_tanh(src, dst, n):
        dst[:n] = torch.tanh(torch.from_numpy(np.ascontiguousarray(src[:n]))).numpy()


def _tanh_into_py(src, dst, n):
    """dst[:n] = torch.tanh(src[:n]), from compiled code (the self-check's entry point)."""
    vms_tanh(src, dst, n)


tanh_into = _jit(_tanh_into_py)


def _check_tanh(seed: int) -> bool:
    """Whether tanh_into equals torch.tanh bit for bit (NaN as NaN) on special and spread values, all tails."""
    rng = np.random.default_rng(seed)
    f32 = np.finfo(np.float32)
    special = np.array(
        [0.0, -0.0, np.inf, -np.inf, np.nan, f32.tiny, -f32.tiny, f32.smallest_subnormal, f32.max, -f32.max,
         1e-20, 1e-8, 0.5, 1.0, 8.66, 9.0, 10.0, 20.0, 88.0],
        np.float32,
    )  # fmt: skip
    spread = (rng.standard_normal(60_000) * np.exp(rng.uniform(-30.0, 5.0, 60_000))).astype(np.float32)
    bits = rng.integers(0, 2**32, 20_000, dtype=np.uint64).astype(np.uint32).view(np.float32)  # any pattern
    x = np.concatenate([special, -special, spread, bits])
    for n in (*range(1, 65), x.size):  # every tail of VML's vectors, then all at once
        for start in (0, 7, 33):
            src = np.ascontiguousarray(x[start : start + n])
            got = np.empty_like(src)
            tanh_into(src, got, src.size)
            want = torch.tanh(torch.from_numpy(src)).numpy()
            same = (got.view(np.int32) == want.view(np.int32)) | (np.isnan(got) & np.isnan(want))
            if not same.all():
                return False
    return True


def vml_tanh() -> bool:
    """Whether compiled code may call torch.tanh's function here (vms_tanh): found and checked (cached)."""
    with _lock:
        if "vml_tanh" not in _state:
            ok = False
            if _ADDRESS and os.environ.get("TORCHBC_KERNELS", "1") != "0":
                try:
                    ok = _check_tanh(97531)
                except Exception as e:  # pragma: no cover - a numba that cannot compile here
                    _state["error"] = f"{type(e).__name__}: {e}"
            _state["vml_tanh"] = ok
        return bool(_state["vml_tanh"])
