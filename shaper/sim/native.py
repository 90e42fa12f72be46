"""The cpu backend's physics as an XLA custom call, so a whole episode is one XLA program.

`native.cc` is compiled on first use with the machine's C++ compiler (`$CXX`, else `c++`)
against the installed mujoco wheel's headers and library and JAX's FFI headers, into
`~/.cache/shaper/native/` (`SHAPER_NATIVE_CACHE` overrides), keyed by the source, the
compile command, the versions and the machine. Without a compiler the cpu backend steps
through `mujoco.batch` instead (`available()` says why not); `SHAPER_NATIVE=0` chooses that
on purpose.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import pathlib
import platform
import shutil
import subprocess
import tempfile

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from shaper import rules

SOURCE = pathlib.Path(__file__).with_name("native.cc")
TARGET = "shaper_step"

# The rules' output for one simulation after a control step, packed into one float32 row: its
# fields in order, with their widths. This list is the layout's one definition: the cpu
# backend packs and reads rows by OUT_SLICES, and native.cc is compiled with each field's
# offset and width as macros (SHAPER_OUT_<FIELD>, SHAPER_OUT_<FIELD>_WIDTH, SHAPER_OUT_WIDTH)
# and checks the widths it needs.
OUT_FIELDS = (("ctrl", 3), ("relaunch", 1), ("revive", 1), ("polygon_qpos", 3),
              ("polygon_qvel", 3), ("cannon_quat", 4), ("shape", 1), ("kick", 1),
              ("polygon_dqvel", 3), ("aim", 1),
              ("events", len(rules.EVENTS)))
OUT_SLICES = {}
OUT_WIDTH = 0
for _name, _width in OUT_FIELDS:
    OUT_SLICES[_name] = slice(OUT_WIDTH, OUT_WIDTH + _width)
    OUT_WIDTH += _width


def pack_out(fields: dict):
    """One simulation's output row (OUT_WIDTH,) float32 from {field: value} of OUT_FIELDS
    (traceable; each value flattened, its size checked against the field's width)."""
    if set(fields) != set(OUT_SLICES):
        raise ValueError(f"packed output fields {sorted(fields)}: need {sorted(OUT_SLICES)}")
    parts = [jnp.reshape(fields[name], (-1,)).astype(jnp.float32) for name, _ in OUT_FIELDS]
    for (name, width), part in zip(OUT_FIELDS, parts):
        if part.shape != (width,):
            raise ValueError(f"packed output field {name}: {part.shape[0]} values, the layout has {width}")
    return jnp.concatenate(parts)


# One simulation's physics state after a control step, as one float32 row: mjData's fields in
# order, each with its size, the name of an mjModel size (an array of that many floats) or 1 (a
# scalar). This list is the row's one definition: native.cc is compiled with it as the X-macro
# SHAPER_STATE_FIELDS (its ReadState and the row's width), the batch loop concatenates the same
# fields of mujoco.batch's arrays, and the rules find them by state_slices.
STATE_FIELDS = (("qpos", "nq"), ("qvel", "nv"), ("sensordata", "nsensordata"), ("time", 1))


def state_slices(model) -> dict:
    """{field: slice} of STATE_FIELDS in one simulation's state row of `model`."""
    slices, at = {}, 0
    for name, size in STATE_FIELDS:
        n = getattr(model, size) if isinstance(size, str) else size
        slices[name], at = slice(at, at + n), at + n
    return slices


def state_width(model) -> int:
    """Floats of one simulation's state row of `model` (STATE_FIELDS)."""
    return max([0, *(where.stop for where in state_slices(model).values())])


def layout_flags() -> list:
    """The compiler's -D flags that give native.cc the layouts of OUT_FIELDS (offsets and
    widths) and STATE_FIELDS (SHAPER_STATE_FIELDS(ARRAY, SCALAR): ARRAY(field, model size) for
    an array, SCALAR(field) for one float)."""
    flags = [f"-DSHAPER_OUT_WIDTH={OUT_WIDTH}"]
    for name, where in OUT_SLICES.items():
        flags += [f"-DSHAPER_OUT_{name.upper()}={where.start}",
                  f"-DSHAPER_OUT_{name.upper()}_WIDTH={where.stop - where.start}"]
    state = []
    for name, size in STATE_FIELDS:
        if isinstance(size, str) and size.isidentifier():
            state.append(f"ARRAY({name},{size})")
        elif size == 1:
            state.append(f"SCALAR({name})")
        else:
            raise ValueError(f"state field {name}: size {size!r}, need an mjModel size's name or 1")
    return flags + [f"-DSHAPER_STATE_FIELDS(ARRAY,SCALAR)={' '.join(state)}"]


class NativeUnavailable(RuntimeError):
    """The native stepper cannot be built or loaded here."""


def _mujoco_dir() -> pathlib.Path:
    return pathlib.Path(mujoco.__file__).parent


def _library() -> pathlib.Path:
    found = sorted(_mujoco_dir().glob("libmujoco.so*"))
    if not found:
        raise NativeUnavailable(f"no libmujoco.so in {_mujoco_dir()}")
    return found[0]


def _cache_dir() -> pathlib.Path:
    root = os.environ.get("SHAPER_NATIVE_CACHE") or "~/.cache/shaper/native"
    return pathlib.Path(os.path.expanduser(root))


def _command(cxx: str, out: str) -> list:
    mujoco_lib = _library()
    return [cxx, "-O2", "-std=c++17", "-shared", "-fPIC", "-pthread", *layout_flags(),
            f"-I{_mujoco_dir() / 'include'}", f"-I{jax.ffi.include_dir()}", str(SOURCE),
            "-o", out, str(mujoco_lib), f"-Wl,-rpath,{mujoco_lib.parent}"]


def build() -> pathlib.Path:
    """The compiled library, built once per source, command, versions and machine."""
    cxx = os.environ.get("CXX") or shutil.which("c++") or shutil.which("g++")
    if not cxx:
        raise NativeUnavailable("no C++ compiler found (set CXX or install g++)")
    import jaxlib
    key = hashlib.sha256(SOURCE.read_bytes())
    key.update(" ".join([*_command(cxx, "OUT"), mujoco.__version__, jax.__version__,
                         jaxlib.__version__, platform.machine()]).encode())
    lib = _cache_dir() / f"shaper_native_{key.hexdigest()[:16]}.so"
    if lib.exists():
        return lib
    lib.parent.mkdir(parents=True, exist_ok=True)
    # Built under a temporary name and renamed: a concurrent process sees all of it or none.
    fd, tmp = tempfile.mkstemp(suffix=".so.tmp", dir=lib.parent)
    os.close(fd)
    try:
        cmd = _command(cxx, tmp)
        try:
            done = subprocess.run(cmd, capture_output=True, text=True)
        except OSError as e:
            raise NativeUnavailable(f"running the C++ compiler {cxx!r} failed: {e}") from e
        if done.returncode != 0:
            raise NativeUnavailable(f"compiling {SOURCE.name} failed:\n{' '.join(cmd)}\n"
                                    f"{done.stderr[-2000:]}")
        os.replace(tmp, lib)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return lib


def _open():
    """The library, loaded; a cached one that does not load (cut short, say) is built again."""
    lib = build()
    try:
        return ctypes.CDLL(str(lib))
    except OSError:
        lib.unlink(missing_ok=True)
        return ctypes.CDLL(str(build()))


_loaded = {}


def _load():
    """The loaded library with the custom call registered with JAX; NativeUnavailable, once
    found, is raised again without another build."""
    if "error" in _loaded:
        raise _loaded["error"]
    if "lib" in _loaded:
        return _loaded["lib"]
    try:
        if os.environ.get("SHAPER_NATIVE", "1") == "0":
            raise NativeUnavailable("SHAPER_NATIVE=0")
        try:
            lib = _open()
        except OSError as e:
            raise NativeUnavailable(f"loading the native library failed: {e}") from e
    except NativeUnavailable as e:
        _loaded["error"] = e
        raise
    lib.shaper_create.restype = ctypes.c_int
    lib.shaper_create.argtypes = [ctypes.POINTER(ctypes.c_void_p), ctypes.c_int, ctypes.c_int,
                                  ctypes.c_int, ctypes.c_int, ctypes.POINTER(ctypes.c_int),
                                  ctypes.c_char_p, ctypes.c_int]
    lib.shaper_destroy.argtypes = [ctypes.c_int]
    lib.shaper_start.restype = ctypes.c_int
    lib.shaper_start.argtypes = [ctypes.c_int, ctypes.c_void_p, ctypes.c_void_p]
    lib.shaper_physics_seconds.restype = ctypes.c_double
    lib.shaper_physics_seconds.argtypes = [ctypes.c_int]
    lib.shaper_state_width.restype = ctypes.c_int
    lib.shaper_state_width.argtypes = [ctypes.c_int]
    jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.ShaperStep), platform="cpu")
    _loaded["lib"] = lib
    return lib


def available() -> str | None:
    """None where the native stepper works here, else why not."""
    try:
        _load()
    except NativeUnavailable as e:
        return str(e)
    return None


class Stepper:
    """nsim simulations of `models[0]` in C MuJoCo on `threads` threads.

    models: the scene as compiled, then the scene with each shape in play (a relaunch's shape
    s runs on models[1 + s]). ids: the polygon's qpos addresses (3) and dofs (3), and the
    cannon's mocap id. Each step reads the rules' output rows as OUT_FIELDS lays them out and
    returns state rows as STATE_FIELDS does (`state_slices`, `state_width`).
    """

    def __init__(self, models, nsim: int, threads: int, substeps: int, ids):
        lib = _load()
        self._lib = lib
        base = models[0]
        self.nsim, self.nmocap = nsim, base.nmocap
        self.state_slices = state_slices(base)
        self.state_width = state_width(base)
        ptrs = (ctypes.c_void_p * len(models))(*[m._address for m in models])
        ids = (ctypes.c_int * 7)(*map(int, ids))
        err = ctypes.create_string_buffer(256)
        self.id = lib.shaper_create(ptrs, len(models), nsim, threads, substeps, ids, err, 256)
        if self.id < 0:
            raise NativeUnavailable(err.value.decode())
        built = lib.shaper_state_width(self.id)
        if built != self.state_width:
            raise NativeUnavailable(f"the native library's state rows are {built} floats, "
                                    f"STATE_FIELDS makes {self.state_width}")

    def __del__(self):
        if getattr(self, "id", -1) >= 0:
            self._lib.shaper_destroy(self.id)

    def start(self, mocap_pos, mocap_quat):
        """Every simulation reset, at time 0, its mocap bodies placed: (nsim, nmocap, 3|4)."""
        pos = np.ascontiguousarray(mocap_pos, np.float64)
        quat = np.ascontiguousarray(mocap_quat, np.float64)
        if pos.shape != (self.nsim, self.nmocap, 3) or quat.shape != (self.nsim, self.nmocap, 4):
            raise ValueError(f"mocap shapes {pos.shape}, {quat.shape}: need "
                             f"({self.nsim}, {self.nmocap}, 3) and (..., 4)")
        if self._lib.shaper_start(self.id, pos.ctypes.data, quat.ctypes.data) != 0:
            raise RuntimeError(f"native stepper {self.id} is gone")

    @property
    def physics_seconds(self) -> float:
        """Seconds spent stepping since `start`."""
        return self._lib.shaper_physics_seconds(self.id)


def step(handle, out, width: int):
    """Traceable: write the rules' output (nsim, OUT_WIDTH) back into the simulations of the
    stepper `handle` (its `id` as an int32 array: an argument of the program, not a constant of
    it, so one compiled program serves every stepper of its sizes), run one control step, and
    return (nsim, width) float32 state rows, STATE_FIELDS of each simulation."""
    call = jax.ffi.ffi_call(TARGET, jax.ShapeDtypeStruct((out.shape[0], width), jnp.float32),
                            has_side_effect=True)
    return call(jnp.reshape(handle, (1,)), out.astype(jnp.float32))
