"""Where a compiled program's device time goes: one call under jax.profiler, its kernels summed
by the source line JAX recorded for each (the compiled HLO's metadata).

`profile_call(call, hlo_text, steps)` runs `call()` once under the profiler and returns:
wall seconds of the call; kernel seconds (the summed duration of every kernel or, on a CPU,
every XLA op) and their count, in all and by source: `mjx:<scope>` for an op inside
mujoco.mjx's `step` (its named scopes, e.g. `mjx:forward/solve`), `shaper:<module>` for this
project's code, `other:<file>` for the rest, `(none)` where the compiled op kept no source.
On a GPU also the device-to-host copies (a while loop whose trip count XLA cannot see waits on
one per iteration) and the device's idle time between its first and last kernel, per control
step (`gap_per_step_us`: launches and host waits); on a CPU, where ops run on several threads
at once, that is None.
"""

from __future__ import annotations

import collections
import pathlib
import re
import tempfile
import time

import jax

# Compiled HLO text: an instruction (its name, the rest of its line), a computation's header,
# and the tables its metadata's stack_frame_id points into.
_INSTRUCTION = re.compile(r"^\s*(?:ROOT\s+)?%?([\w.\-]+)\s*=\s*(.*)$")
_COMPUTATION = re.compile(r"^(?:ENTRY\s+)?%?([\w.\-]+)\s.*\{\s*$")
_TABLE_ROW = re.compile(r'^(\d+)\s+(?:"(.*)"|\{(.*)\})\s*$')
# Control flow holds other ops' events (on a CPU, where they nest): counting it would count
# them twice.
_CONTROL = re.compile(r"^(while|conditional|call)(\.\d+)?$")
_FIELD = re.compile(r'(\w+)=(?:"([^"]*)"|([\w.\-]+))')


def _fields(text: str) -> dict:
    return {m.group(1): m.group(2) if m.group(2) is not None else m.group(3)
            for m in _FIELD.finditer(text)}


def sources(hlo_text: str) -> dict:
    """HLO instruction name -> (category, 'file:function:line') of the innermost frame JAX
    recorded for it (a fusion without its own, that of the first op inside it that has one)."""
    tables, table = {}, None
    own, calls, first_in = {}, {}, {}
    computation = None
    for line in hlo_text.splitlines():
        if line in ("FileNames", "FunctionNames", "FileLocations", "StackFrames"):
            table = tables.setdefault(line, {})
            continue
        row = _TABLE_ROW.match(line) if table is not None else None
        if row:
            table[int(row.group(1))] = row.group(2) if row.group(2) is not None else _fields(row.group(3))
            continue
        table = None
        header = _COMPUTATION.match(line)
        if header and "=" not in line.split("{")[0]:
            computation = header.group(1)
            continue
        match = _INSTRUCTION.match(line)
        if not match:
            continue
        name, rest = match.groups()
        meta = re.search(r"metadata=\{([^}]*)\}", rest)
        fields = _fields(meta.group(1)) if meta else {}
        if "stack_frame_id" in fields or "op_name" in fields:
            own[name] = (fields.get("stack_frame_id"), fields.get("op_name", ""))
            if computation is not None:
                first_in.setdefault(computation, own[name])
        called = re.search(r"calls=%?([\w.\-]+)", rest)
        if called:
            calls[name] = called.group(1)
    files, functions = tables.get("FileNames", {}), tables.get("FunctionNames", {})
    locations, frames = tables.get("FileLocations", {}), tables.get("StackFrames", {})

    def where(meta):
        frame_id, op_name = meta
        frame = frames.get(int(frame_id), {}) if frame_id is not None else {}
        loc = locations.get(int(frame.get("file_location_id", 0)), {})
        path = files.get(int(loc.get("file_name_id", 0)))
        scope = mjx_scope(op_name)
        cat = category(path) if path is not None else None
        # mujoco.mjx's own frames are not recorded (JAX keeps user frames), its named scopes
        # are: an op inside mjx.step is charged to its scope, but for the mend's own code.
        if scope and cat != "shaper:sim/collision":
            cat = f"mjx:{scope}"
        if cat is None:
            return None
        line = (f"{pathlib.Path(path).name}:{functions.get(int(loc.get('function_name_id', 0)), '?')}:"
                f"{loc.get('line', '?')}" if path is not None else op_name)
        return cat, (f"{line} ({scope})" if scope and not cat.startswith("mjx:") else line)

    out = {}
    for name in set(own) | set(calls):
        meta = own.get(name, first_in.get(calls.get(name)))
        found = where(meta) if meta is not None else None
        if found:
            out[name] = found
    return out


def mjx_scope(op_name: str) -> str | None:
    """'forward/fwd_position' of an op_name inside mujoco.mjx's `step` named scope: its first
    two named scopes (plain names; transforms and loops left out), or None outside it."""
    # A named scope under vmap reads vmap(name); a jitted function jit(name) is no scope.
    parts = [re.sub(r"^(?:vmap\()+([a-z_][a-z0-9_]*)\)+$", r"\1", p) for p in op_name.split("/")]
    if "step" not in parts[:-1]:
        return None
    inner = parts[parts.index("step") + 1:-1]
    named = [p for p in inner if re.fullmatch(r"[a-z_][a-z0-9_]*", p)
             and p not in ("while", "body", "cond", "closed_call", "cond_fun", "body_fun")
             and not p.startswith("branch_")]
    return "/".join(named[:2]) or "step"


def category(path: str) -> str:
    """`mjx:<module>` for mujoco.mjx's files, `shaper:<module path>` for this project's."""
    parts = pathlib.PurePath(path).parts
    stem = pathlib.PurePath(path).stem
    if "mjx" in parts and "mujoco" in parts:
        return f"mjx:{stem}"
    if "shaper" in parts:
        i = len(parts) - 1 - parts[::-1].index("shaper")
        return "shaper:" + "/".join(parts[i + 1:-1] + (stem,))
    return f"other:{stem}"


def _events(profile):
    """(on a GPU?, [event]): the events of the GPU planes' streams, or where there is no GPU
    plane (a CPU), of the host's threads."""
    planes = list(profile.planes)
    device = [p for p in planes if p.name.startswith("/device:") and "GPU" in p.name]
    events = []
    for plane in device or [p for p in planes if p.name.startswith("/host:")]:
        lines = list(plane.lines)
        streams = [l for l in lines if l.name.startswith("Stream")]
        for line in (streams if device and streams else lines):
            events.extend(line.events)
    return bool(device), events


def profile_call(call, hlo_text: str, steps: int, top: int = 20) -> dict:
    """Run `call()` once under jax.profiler and sum its kernels' time by source (module doc).
    `steps`: control steps of the call, for the per-step figures."""
    from jax.profiler import ProfileData
    names = sources(hlo_text)
    with tempfile.TemporaryDirectory() as tmp:
        jax.profiler.start_trace(tmp)
        t0 = time.perf_counter()
        jax.block_until_ready(call())
        wall = time.perf_counter() - t0
        jax.profiler.stop_trace()
        files = sorted(pathlib.Path(tmp).rglob("*.xplane.pb"))
        if not files:
            return {"error": "the profiler wrote no trace"}
        profile = ProfileData.from_file(str(files[-1]))
        by_source = collections.Counter()
        count_by_source = collections.Counter()
        by_op = collections.Counter()
        op_count = collections.Counter()
        kernels = copies = 0
        kernel_ns = 0.0
        first, last = None, None
        on_gpu, events = _events(profile)
        for event in events:
            stats = dict(event.stats)
            name = event.name
            if "memcpy" in name.lower():
                copies += "dtoh" in name.lower().replace("_", "") or "d2h" in name.lower()
                continue
            # Every event of a GPU stream is a kernel; its op is the annotation XLA gave it, or
            # else its name (XLA names a fusion's kernel after it, '.' as '_').
            op = stats.get("hlo_op")
            if op is None and on_gpu:
                op = name if name in names else re.sub(r"_(\d+)$", r".\1", name)
            if op is None or _CONTROL.match(op):
                continue
            duration = float(event.duration_ns)
            kernels += 1
            kernel_ns += duration
            cat, where = names.get(op, ("(none)", op))
            by_source[cat] += duration
            count_by_source[cat] += 1
            by_op[(cat, where)] += duration
            op_count[(cat, where)] += 1
            start = float(event.start_ns)
            first = start if first is None else min(first, start)
            last = start + duration if last is None else max(last, start + duration)
    kernel_s = kernel_ns * 1e-9
    span = (last - first) * 1e-9 if first is not None else 0.0
    return {
        "wall_seconds": wall, "kernel_seconds": kernel_s, "kernel_span_seconds": span,
        "steps": steps, "kernels": kernels, "kernels_per_step": kernels / steps,
        "device_to_host_copies": copies if on_gpu else None,
        "gap_per_step_us": max(span - kernel_s, 0.0) / steps * 1e6 if on_gpu else None,
        "by_source": {k: v * 1e-9 for k, v in by_source.most_common()},
        "kernels_by_source": dict(count_by_source.most_common()),
        "top_ops": [{"source": cat, "where": where, "seconds": v * 1e-9,
                     "count": op_count[(cat, where)]}
                    for (cat, where), v in by_op.most_common(top)],
    }


def format_profile(record: dict, width: int = 8) -> str:
    """A few lines of a profile_call record: totals, then the largest sources."""
    if "error" in record:
        return record["error"]
    total = record["kernel_seconds"] or 1.0
    head = (f"wall {record['wall_seconds']:.3f} s, kernels {record['kernel_seconds']:.3f} s "
            f"({record['kernels']} = {record['kernels_per_step']:.0f} a control step)")
    if record["gap_per_step_us"] is not None:
        head += (f", idle {record['gap_per_step_us']:.0f} us a control step, "
                 f"{record['device_to_host_copies']} device-to-host copies")
    count = record["kernels_by_source"]
    rows = [f"  {v / total:6.1%}  {count[k] / record['steps']:7.0f} kernels a step  {k}"
            for k, v in list(record["by_source"].items())[:width]]
    return "\n".join([head, *rows])
