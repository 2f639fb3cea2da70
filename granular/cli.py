"""Command line: ``granular validate | run | plugins | schema``.

Exit codes: 0 success; 1 the run finished without converging; 2 bad input
(spec, file, arguments) or refused (an output that is an input, a file in use, a failed
analysis) - reported in one line per problem, no traceback; 130 interrupted (Ctrl-C).
"""
from __future__ import annotations

import argparse
import json
import math
import sys


EXIT_CONVERGED, EXIT_NOT_CONVERGED, EXIT_BAD_INPUT, EXIT_INTERRUPTED = 0, 1, 2, 130


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse exits with 2 too; keep its message short
        self.print_usage(sys.stderr)
        print(f"granular: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def _json_default(o):
    import numpy as np

    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    raise TypeError(type(o))


def _clean(v):
    """A JSON-safe scalar: NumPy scalars as Python ones, NaN and ±inf as ``None``."""
    if hasattr(v, "item") and not isinstance(v, (list, dict, str)):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def cmd_validate(args) -> int:
    from .spec import RunSpec

    spec = RunSpec.from_file(args.spec)
    print(f"{args.spec}: valid run spec ({spec.n_grains} grains, "
          f"{', '.join(sorted({g.shape['kind'] for g in spec.grains}))}; potential "
          f"{spec.potential['kind']}, cell {spec.cell['kind']}, protocol {spec.protocol['kind']}, "
          f"optimizer {spec.optimizer['kind']})")
    if args.print:
        print(spec.to_json())
    return 0


def cmd_run(args) -> int:
    from .io.atomic import refuse_same
    from .io.hdf5 import check_writable, read_run
    from .simulation import Simulation
    from .spec import RunSpec

    if args.resume:
        out = args.resume
        data = read_run(out)
        stored = data.get("spec")  # JSON text or its data: RunSpec.from_stored takes either
        spec = RunSpec.from_stored(stored, source=f"{out} (stored spec)")
        if args.spec is not None:
            from .spec import same_spec

            refuse_same(out, ("the spec", args.spec), option="--resume")
            given = RunSpec.from_file(args.spec)
            diff = same_spec(stored, given, source=f"{out} (stored spec)")
            if diff is not None:
                raise ValueError(f"{args.spec}: differs from the spec stored in {out} (at {diff}); "
                                 "resume with the file alone")
    else:
        if args.spec is None:
            raise ValueError("run: give a SPEC file (or --resume RUN.h5)")
        out = args.out
        if out is not None:
            refuse_same(out, ("the spec", args.spec))
        spec = RunSpec.from_file(args.spec)
        if out is not None:
            refuse_same(out, *_spec_inputs(spec))
            check_writable(out)
    from ._numba import all_threads, quiet_thread_wait, thread_count, threads

    n_threads = thread_count(args.threads) or all_threads()
    sim = Simulation(spec)
    quiet_thread_wait()
    with threads(n_threads):
        result = sim.run(out=out, progress=not args.quiet, resume=bool(args.resume))
    s = result.summary
    if s.get("warning"):
        print(f"granular: warning: {s['warning']}", file=sys.stderr)
    if args.json:
        print(json.dumps({k: _clean(v) for k, v in s.items()}, default=_json_default))
    elif not args.quiet:
        print(f"{'converged' if s['converged'] else 'NOT converged'}: N={s['n_grains']} "
              f"φ={s['density']:.6f} p_int/p_ext={s['pressure_ratio']:.9f} "
              f"τ_max/p={s['max_shear_ratio']:.2e} iterations={s['iterations']} "
              f"evaluations={s['evaluations']} wall={s['wall_time_s']:.1f}s"
              + (f" → {out}" if out else ""))
    failed = getattr(result, "analysis_errors", None) or {}
    for kind, msg in failed.items():
        print(f"granular: error: analysis {kind} failed: {msg}"
              + (f"; the run itself is stored in {out} (rerun the analysis with `granular analyze "
                 f"{out} NAME`)" if out else ""), file=sys.stderr)
    if failed:
        return EXIT_BAD_INPUT
    return 0 if s["converged"] else 1


def _spec_inputs(spec) -> list[tuple[str, str]]:
    """The files a spec reads (a file start, mesh shapes), as ``(what, path)`` pairs."""
    out = []
    if getattr(spec.initial, "kind", None) == "file":
        out.append(("the spec's initial file", spec.initial.path))
    for k, g in enumerate(spec.grains):
        if isinstance(g.shape.get("path"), str):
            out.append((f"the mesh of grains.{k}", g.shape["path"]))
    return out


def cmd_analyze(args) -> int:
    from .analyze import analyze_file, to_jsonable

    results = analyze_file(args.run, args.names or None)
    if args.json:
        print(json.dumps(to_jsonable(results)))
    else:
        for kind, res in results.items():
            scalars = {k: v for k, v in res.items() if isinstance(v, (int, float, bool))}
            print(f"{kind}: " + ", ".join(f"{k}={v:.6g}" if isinstance(v, float) else f"{k}={v}"
                                          for k, v in scalars.items()))
        print(f"stored under /analysis in {args.run}")
    return 0


def cmd_plugins(args) -> int:
    from .registry import all_plugins

    groups = all_plugins()
    if args.json:
        print(json.dumps({role: [vars(i) for i in infos] for role, infos in groups.items()}, indent=2))
        return 0
    for role, infos in groups.items():
        print(f"{role}:")
        for i in infos:
            print(f"  {i.name:<24} {i.value:<55} [{i.distribution} {i.version}]")
    return 0


def cmd_schema(args) -> int:
    from .spec import run_spec_schema

    print(json.dumps(run_spec_schema(), indent=2))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="granular", description="Stress-controlled jamming of soft frictionless grains.")
    from . import __version__

    p.add_argument("--version", action="version", version=f"granular {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    v = sub.add_parser("validate", help="check a run spec")
    v.add_argument("spec")
    v.add_argument("--print", action="store_true", help="print the spec with every default filled in")
    v.set_defaults(func=cmd_validate)
    r = sub.add_parser("run", help="run a spec")
    r.add_argument("spec", nargs="?")
    r.add_argument("--out", help="HDF5 run file to write")
    r.add_argument("--resume", metavar="RUN.h5", help="continue the unfinished run in this file")
    r.add_argument("--quiet", action="store_true", help="no progress display")
    r.add_argument("--json", action="store_true", help="print the summary as one JSON line (last line)")
    r.add_argument("--threads", type=int, metavar="N",
                   help="threads of the parallel pair loop (default: $GRANULAR_THREADS, else all "
                        "cores); the result is the same for any N")
    r.set_defaults(func=cmd_run)
    an = sub.add_parser("analyze", help="run analyses on a saved run and store them in the file")
    an.add_argument("run", metavar="RUN.h5")
    an.add_argument("names", nargs="*", help="analyses to run (default: those the spec lists and every "
                    "cheap registered analysis that applies to the grains; costly ones only when named)")
    an.add_argument("--json", action="store_true", help="print the results as one JSON line")
    an.set_defaults(func=cmd_analyze)
    pl = sub.add_parser("plugins", help="list registered plugins by group")
    pl.add_argument("--json", action="store_true")
    pl.set_defaults(func=cmd_plugins)
    sc = sub.add_parser("schema", help="print the JSON Schema of a run spec")
    sc.set_defaults(func=cmd_schema)
    # Commands that live in their own modules (sweeps, export, rendering): each module
    # offers `register(subparsers)`; importing it must stay cheap (no heavy imports).
    from importlib import import_module

    for name in _COMMAND_MODULES:
        try:
            mod = import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name and name.startswith(exc.name):
                continue
            raise
        mod.register(sub)
    return p


_COMMAND_MODULES = ("granular.sweep.cli", "granular.export.cli")


def main(argv=None) -> int:
    from ._interrupt import installed

    # the imports are inside the handled block: Ctrl-C while pydantic, numpy or a plugin
    # loads exits 130 like any other, without a traceback
    try:
        with installed():
            return _main(argv)
    except KeyboardInterrupt:
        print("granular: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED
    except SystemError as exc:
        # Ctrl-C while a compiled kernel runs: the KeyboardInterrupt is set while the
        # kernel's C wrapper returns a result, and CPython reports it as a SystemError
        # whose cause is the KeyboardInterrupt
        if _interrupted(exc):
            print("granular: interrupted", file=sys.stderr)
            return EXIT_INTERRUPTED
        raise


def _main(argv) -> int:
    """The command; an interrupt (plain or as a SystemError) is :func:`main`'s to report."""
    from .io.hdf5 import RunFileError
    from .registry import RegistryError
    from .spec import SpecError

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (SpecError, RunFileError, RegistryError, ValueError, OSError) as exc:
        print(f"granular: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except MemoryError:
        print("granular: error: out of memory (is a size in the spec or the arguments absurd?)",
              file=sys.stderr)
        return EXIT_BAD_INPUT
    except RecursionError:
        print("granular: error: input nested too deeply", file=sys.stderr)
        return EXIT_BAD_INPUT


def _interrupted(exc: BaseException) -> bool:
    """Whether ``exc`` is, or was caused by, a KeyboardInterrupt (through its chain)."""
    seen = set()
    while exc is not None and id(exc) not in seen:
        if isinstance(exc, KeyboardInterrupt):
            return True
        seen.add(id(exc))
        exc = exc.__cause__ or exc.__context__
    return False


def _one_line(exc: BaseException) -> str:
    """The message of an error for the terminal: a SpecError's own lines (one per problem)
    are kept; any other message is folded into one line."""
    from .spec import SpecError

    text = str(exc)
    if isinstance(exc, SpecError):
        return text
    return " ".join(text.split())


if __name__ == "__main__":
    raise SystemExit(main())
