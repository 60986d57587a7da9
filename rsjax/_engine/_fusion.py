"""The engine's compiler options: XLA:CPU's multi-output fusion (through a hook into JAX's private
compile-options path, for the engine's compilations only) and the preferred SIMD width."""

from __future__ import annotations

import functools
import os


@functools.cache
def prefer_vector_width() -> int | None:
    """The SIMD width (bits) the engine asks XLA:CPU to prefer: 512 where the CPU has AVX-512
    (XLA's default is 256 there, and the engine's loops are wide enough to gain; rsjax bench
    compares), None elsewhere. RSJAX_PREFER_VECTOR_WIDTH overrides it (0: XLA's default)."""
    env = os.environ.get("RSJAX_PREFER_VECTOR_WIDTH")
    if env is not None:
        return int(env) or None
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("flags"):
                    return 512 if "avx512f" in line.split() else None
    except OSError:
        pass
    return None


# XLA:CPU fuses element-wise work into single-output loops by default: each of a step's outputs (five
# state components, the flags, the records) recomputes the whole step inside its own loop. Its
# multi-output fusion pass computes them once (rsjax bench records which of the two the engine got),
# but it is switched on only by the backend extra option ``xla_cpu_use_multi_output_fusion``, a map
# entry of DebugOptions that neither XLA_FLAGS-per-call nor jax.jit(compiler_options=...) can set.
# Turning it on for the whole process (XLA_FLAGS) is not safe: XLA 0.10 aborts the process when it
# fuses sibling scatters (``symbolic_map.cc: Check failed: GetNumDims() == other.GetNumResults()``),
# which ordinary user code does. So the option is added to the serialized CompileOptions of the
# engine's compilations only, marked by the key below in their compiler_options. The engine is
# written without scatters.
# If JAX's internals differ from what this expects, nothing is patched and the engine falls back to
# its barrier formulation (slower, same numbers). RSJAX_FUSION=off (read once, at the engine's first
# compilation) leaves JAX untouched in the same way: the process's compile path is then JAX's own.

MOF_KEY = "rsjax_multi_output_fusion"
# XLA:CPU compiles a while loop whose carry is under xla_cpu_small_while_loop_byte_threshold bytes
# (default 1024) into one function ("small call") instead of running each fusion of its body as a
# thunk of its own; the adaptive kernel's attempt loop carries about 60 rows of a block of lanes,
# so it asks for a threshold above that (a backend extra option too: set the same way)
SMALL_LOOP_KEY = "rsjax_small_while_loop"
SMALL_LOOP_BYTES = 1 << 30
FUSION_ENV = "RSJAX_FUSION"  # "off": never install the hook
TESTED_JAX = {(0, 10)}  # (major, minor) releases the hook below was checked on; see pyproject's bound


def _proto_field(num: int, payload: bytes) -> bytes:
    def varint(n):
        out = bytearray()
        while True:
            b, n = n & 0x7F, n >> 7
            out.append(b | (0x80 if n else 0))
            if not n:
                return bytes(out)

    return varint(num << 3 | 2) + varint(len(payload)) + payload


# CompileOptionsProto.executable_build_options (3) . debug_options (3) . xla_backend_extra_options
# (500, map<string, string>) {key (1), value (2)}; appending a message field merges it.
def _extra_option(key: bytes, value: bytes) -> bytes:
    return _proto_field(3, _proto_field(3, _proto_field(500, _proto_field(1, key) + _proto_field(2, value))))


_MOF_BYTES = _extra_option(b"xla_cpu_use_multi_output_fusion", b"")
_SMALL_LOOP_BYTES = _extra_option(b"xla_cpu_small_while_loop_byte_threshold", str(SMALL_LOOP_BYTES).encode())


@functools.cache
def multi_output_fusion() -> bool:
    """Install (once) the hook that gives compilations marked with MOF_KEY XLA:CPU's multi-output
    fusion. Returns whether it is available. On a JAX outside the versions the hook was written
    and tested against (TESTED_JAX), it warns once and is not installed: the engine then uses its
    barrier formulation (same numbers, slower). With RSJAX_FUSION=off it is not installed either
    (JAX's compile path stays as shipped), silently: that is what was asked."""
    import warnings

    import jax

    if os.environ.get(FUSION_ENV, "").strip().lower() == "off":
        return False
    if tuple(int(x) for x in jax.__version__.split(".")[:2]) not in TESTED_JAX:
        tested = ", ".join(".".join(map(str, v)) for v in TESTED_JAX)
        warnings.warn(
            f"rsjax's XLA fusion hook is tested on JAX {tested}, "
            f"not {jax.__version__}: it stays off, and the engine runs without XLA's "
            "multi-output fusion (the same numbers, more slowly)",
            stacklevel=2,
        )
        return False
    ok = False
    try:
        from jax._src import compiler
        from jax._src.lib import xla_client as xc  # pyright: ignore[reportPrivateImportUsage]

        probe = xc.CompileOptions()
        merged = probe.ParseFromString(probe.SerializeAsString() + _MOF_BYTES)
        if merged is not None and b"xla_cpu_use_multi_output_fusion" in merged.SerializeAsString():
            original = compiler.get_compile_options

            def get_compile_options(*args, **kwargs):
                overrides = kwargs.get("env_options_overrides")
                if not overrides or MOF_KEY not in overrides:
                    return original(*args, **kwargs)
                overrides = dict(overrides)
                want = overrides.pop(MOF_KEY)
                small = overrides.pop(SMALL_LOOP_KEY, False)
                opts = original(*args, **{**kwargs, "env_options_overrides": overrides})
                extra = (_MOF_BYTES if want else b"") + (_SMALL_LOOP_BYTES if small else b"")
                return opts.ParseFromString(opts.SerializeAsString() + extra) if extra else opts

            get_compile_options.__wrapped__ = original
            compiler.get_compile_options = get_compile_options
            ok = True
    except Exception:  # noqa: BLE001 - any mismatch with JAX's internals means: no fusion option
        ok = False
    return ok
