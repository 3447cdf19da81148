"""The kernels' foundation: numba, the compile wrapper every kernel uses, and the cache stamp.

numba is a dependency: every float operation that can change a search's result runs in a kernel of
this package, in an order of its own (design §3.3). Integer-only code (maze generation, the World's
tables) keeps a NumPy form used where numba does not load, and as the kernels' oracle in the tests."""

from __future__ import annotations

import hashlib
import os

try:  # an ordinary dependency, but the toolkit must run (slower) where it cannot load
    import numba

    _NUMBA_ERROR = ""
except Exception as e:  # pragma: no cover - exercised only where numba is missing or broken
    numba = None
    _NUMBA_ERROR = f"{type(e).__name__}: {e}"

_DIR = os.path.dirname(os.path.abspath(__file__))


def package_stamp(directory: str = _DIR) -> str:
    """sha256 over the sources of every module in `directory` (this package): what a cached kernel was
    compiled from. A kernel calls kernels of other modules, which numba inlines into its machine code,
    while numba's own stamp covers only the file a function is defined in; so with numba's stamp an edit
    of one module would leave stale copies of it in the others' caches."""
    h = hashlib.sha256()
    for name in sorted(os.listdir(directory)):
        if name.endswith(".py"):
            with open(os.path.join(directory, name), "rb") as f:
                h.update(name.encode() + b"\0" + f.read() + b"\0")
    return h.hexdigest()


def _use_package_stamp() -> bool:
    """Make numba stamp the caches of this package's kernels with `package_stamp()` (see there): each of
    numba's file-backed cache locators gets a variant, tried first, for functions defined here. False
    (kernels then compile in every process, uncached) where numba's caching is not laid out as known."""
    from numba.core import caching

    impl = getattr(caching, "CacheImpl", None) or getattr(caching, "_CacheImpl", None)
    mixin = getattr(caching, "_SourceFileBackedLocatorMixin", None)
    if impl is None or mixin is None or not isinstance(getattr(impl, "_locator_classes", None), list):
        return False

    try:
        stamp = package_stamp()
    except OSError:  # sources not readable as files (e.g. a zip import): compile in each process
        return False

    def variant(base: type) -> type:
        class PackageStamped(base):  # type: ignore[misc, valid-type]
            def get_source_stamp(self):
                return stamp

            @classmethod
            def from_function(cls, py_func, py_file):
                if os.path.dirname(os.path.abspath(py_file)) != _DIR:
                    return None
                return super().from_function(py_func, py_file)

        PackageStamped.__name__ = PackageStamped.__qualname__ = "TorchbcKernels" + base.__name__
        return PackageStamped

    classes = impl._locator_classes
    if not any(c.__name__.startswith("TorchbcKernels") for c in classes):
        backed = [c for c in classes if isinstance(c, type) and issubclass(c, mixin)]
        impl._locator_classes = [variant(c) for c in backed] + list(classes)
    return True


_CACHE = numba is not None and _use_package_stamp()


def _jit(fn, inline: bool = False):
    """fn compiled (cached, releasing the GIL); with `inline`, compiled into each kernel that calls it
    (for small helpers called in inner loops, where a call costs more than the work)."""
    if numba is None:
        return fn
    return numba.njit(cache=_CACHE, nogil=True, inline="always" if inline else "never")(fn)


def enabled() -> bool:
    """Whether numba loads (the compiled kernels can run)."""
    return numba is not None


def why_disabled() -> str:
    """'' when enabled(); otherwise why numba does not load, for logs and errors."""
    return "" if numba is not None else f"numba does not load ({_NUMBA_ERROR})"


def require(what: str) -> None:
    """Raise a clear error when `what` (a computation that must run in the kernels) cannot run here."""
    if numba is None:
        from torchbc.errors import UsageError

        raise UsageError(f"{what} needs the compiled kernels, and {why_disabled()}; install numba (pip install numba)")
