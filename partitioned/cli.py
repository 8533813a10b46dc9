"""The ``partitioned`` command line: one entry point, one subcommand per job."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from partitioned.config import (GENERATORS, SCHEMA, ConfigError, check_initial_state, load_config,
                                step_count)
from partitioned.scene import Scene

#: exit code -> how the command ended (README.md and docs/outputs.md, "How a run
#: ends", list the same; every other failure is one line on stderr too)
EXIT_CODES = {
    0: "completed",
    1: "an internal error (a defect of this program: the traceback is printed)",
    2: "the command line or the configuration is wrong (refused before any meshing)",
    3: "results cannot be written (an unwritable output directory, a full disk)",
    4: "a checkpoint is missing, corrupt or does not match the run",
    5: "the coupling did not converge or diverged, or the solution blew up across steps "
       "(step, iteration and fields named; everything written so far is kept)",
    130: "interrupted (Ctrl-C, SIGTERM); `partitioned run --resume DIR` continues",
}


def _exit_code_text() -> str:
    return "exit codes:\n" + "\n".join(f"  {code:>3}  {what}" for code, what in EXIT_CODES.items())


class _Parser(argparse.ArgumentParser):
    """An argument parser whose usage errors are one line (exit code 2)."""

    def error(self, message):
        _say(f"{message} (see `{self.prog} --help`)", self.prog)
        self.exit(2)


def _say(text: str, prog: str = "partitioned"):
    """``prog: text`` on stderr, once: by rank 0 under mpirun (the errors
    reported here are raised alike on every rank)."""
    from mpi4py import MPI
    if MPI.COMM_WORLD.rank == 0:
        print(f"{prog}: {text}", file=sys.stderr)


def _at_least(minimum: int):
    """argparse type: an integer >= ``minimum``."""
    def parse(text):
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, not {value}")
        return value
    return parse


def _positive_number(text):
    """argparse type: a finite float > 0."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a number > 0, not {text}")
    return value


def _strategy_filter(patterns, cfg, option="--strategies"):
    """None (the default set), "all", or a filter on strategy names; every
    pattern must match a strategy of :func:`partitioned.experiments.strategies.strategies`."""
    from partitioned.experiments import strategies
    if not patterns:
        return None
    if patterns == ["all"]:
        return "all"
    names = [st["name"] for st in strategies.strategies(cfg)]   # the loose schemes among them
    unknown = [p for p in patterns if not any(p in n for n in names)]
    if unknown:
        raise ConfigError(f"{option} {' '.join(unknown)}: no strategy name contains "
                          f"{'it' if len(unknown) == 1 else 'them'}; names look like "
                          f"{names[0]!r} (scheme/acceleration/transmission; 'all': every one "
                          f"of the {len(names)})")
    return lambda name: any(p in name for p in patterns)


def _output_directory(args, cfg, name: str) -> Path:
    """``--output`` or ``<output.directory>/<name>``, proven writable before any
    meshing (OutputError otherwise)."""
    from partitioned import timeloop
    outdir = Path(args.output or Path(cfg["output"]["directory"]) / name)
    timeloop.check_output_directory(outdir)
    return outdir


def _config_args(p: argparse.ArgumentParser):
    p.add_argument("config", help="scene configuration (TOML)")
    _overrides_arg(p)


def _overrides_arg(p: argparse.ArgumentParser, of: str = ""):
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="SECTION.KEY=VALUE",
                   help=f"override one configuration value{of} (repeatable)")


def _load(args):
    cfg = load_config(args.config, args.overrides)
    step_count(cfg)   # the interval is a whole number of steps
    return cfg, Scene.from_config(cfg)


def cmd_check(args) -> int:
    _, scene = _load(args)
    print(scene.describe())
    return 0


def _mesh(cfg, outdir: Path | None):
    from mpi4py import MPI
    from partitioned.problem_builder import build_mesh_of
    from partitioned.geometry import format_report, mesh_report, write_mesh_outputs
    bundle = build_mesh_of(cfg)
    report = mesh_report(bundle)
    if outdir is not None:
        write_mesh_outputs(bundle, outdir)
    if MPI.COMM_WORLD.rank == 0:
        print(format_report(report))
        if outdir is not None:
            print(f"mesh written to {outdir}/ (mesh.xdmf, mesh.png, report.txt, report.json)")
    return bundle


def cmd_mesh(args) -> int:
    cfg, scene = _load(args)
    _mesh(cfg, _output_directory(args, cfg, "mesh"))
    return 0


def cmd_run(args) -> int:
    from mpi4py import MPI
    from partitioned import checkpoint, timeloop
    from partitioned.placement import Placement
    if args.resume is None and args.config is None:
        raise ConfigError("give a CONFIG to run, or --resume DIR to continue a run")
    manifest = None
    if args.resume is not None:   # the checkpoint and CONFIG checked before anything is written
        manifest = checkpoint.read_manifest(Path(args.resume))
    if args.config is None:  # the checkpointed run's own config
        cfg = checkpoint.stored_config(manifest, args.overrides)
        step_count(cfg)
        scene = Scene.from_config(cfg)
    else:
        cfg, scene = _load(args)
    check_initial_state(cfg)
    protocol = cfg["protocol"]["kind"] != "none"   # the seed's study (partitioned/experiments/physiology.py)
    if protocol:   # what its time loop runs (an injection's valve threshold), checked like it
        from partitioned.experiments import physiology
        cfg = physiology.time_loop_config(cfg)
    if manifest is not None:
        cfg["output"]["directory"] = str(args.resume)
        checkpoint.check_resumable(manifest, cfg, Path(args.resume))
    outdir = args.results = Path(cfg["output"]["directory"])   # named if the coupling fails
    Placement.check(cfg["solver"]["placement"])   # before any meshing
    timeloop.check_output_directory(outdir)
    if MPI.COMM_WORLD.rank == 0:
        print(scene.describe())
    if protocol:
        return physiology.run(cfg, scene, _mesh(cfg, outdir / "mesh"), resume=manifest is not None)
    # not held here: with solver.placement = "own-ranks" the time loop meshes
    # each half of the processes anew and this mesh can go
    return timeloop.run(cfg, scene, _mesh(cfg, outdir / "mesh"), resume=args.resume is not None)


def cmd_compare(args) -> int:
    from mpi4py import MPI
    from partitioned.experiments import compare
    from partitioned.problem_builder import build_problem
    cfg, scene = _load(args)
    from partitioned.config import parse_variant
    variants = ([parse_variant(v, "--variants") for v in args.variants] if args.variants
                else compare.default_variants(cfg))
    if args.steps is not None and args.steps > step_count(cfg):
        raise ConfigError(f"--steps {args.steps}: the scene has {step_count(cfg)} steps; "
                          "extend it with --set time.end_time=...")
    outdir = _output_directory(args, cfg, "compare")
    problem = build_problem(cfg, scene)
    runs, rows = compare.compare(cfg, problem, variants, args.steps, outdir=outdir)
    if MPI.COMM_WORLD.rank == 0:
        compare.write_comparison(rows, outdir, cfg["scene"]["name"], runs)
        print(compare.summary_table(rows))
        print(f"written: {outdir}/comparison.csv (columns: comparison.columns.json, "
              f"docs/study.md), comparison.md, comparison.png")
    return 0


def cmd_study(args) -> int:
    from mpi4py import MPI
    from partitioned.experiments import study
    cfg, _ = _load(args)
    keep = _strategy_filter(args.strategies, cfg)
    if 0 not in args.levels:
        raise ConfigError(f"--levels {' '.join(map(str, args.levels))}: must hold 0, the scene's "
                          "own level, where the coupling strategies run")
    shard = (0, 1)
    if args.shard:   # I/N, written by --workers itself
        i, _, n = args.shard.partition("/")
        if not (i.isdigit() and n.isdigit() and int(i) < int(n)):
            raise ConfigError(f"--shard {args.shard!r} is not I/N with 0 <= I < N")
        shard = (int(i), int(n))
    rows = Path(args.output or Path(cfg["output"]["directory"]) / "study") / "study_rows.json"
    if args.report_only and not rows.is_file():
        raise ConfigError(f"--report-only: {rows.parent}/ holds no study ({rows.name}); give "
                          "the --output of one")
    outdir = _output_directory(args, cfg, "study")
    s = study.run(cfg, outdir, quick=args.quick, tolerances=args.tolerances,
                  max_iterations=args.max_iterations, steps=args.steps, strategy_filter=keep,
                  budget_s=args.budget, shard=shard, workers=args.workers,
                  argv=study.worker_argv(args.argv), report_only=args.report_only,
                  refine=args.refine, levels=tuple(args.levels))
    if args.shard:
        return 0
    if MPI.COMM_WORLD.rank == 0:
        print((outdir / "study_summary.md").read_text())
        print(f"written: {outdir}/study.csv, study.md, study.png, study_summary.md "
              f"({len(s.rows)} runs)")
    return 0


def cmd_stability(args) -> int:
    """How the coupling behaves on this scene: the interface spectrum of every
    transmission x scheme (partitioned/experiments/stability.py), then the one-parameter
    sweep into stiff and extreme cases (partitioned/experiments/sweeps.py); with
    ``--robin-weights`` only the spectral radius over a range of Robin weights
    (partitioned/experiments/robin.py)."""
    from mpi4py import MPI
    from partitioned.experiments import stability, sweeps
    from partitioned.problem_builder import build_problem
    cfg, scene = _load(args)  # checked before any meshing
    keep = _strategy_filter(args.strategies, cfg)
    keep = (lambda name: True) if keep == "all" else keep
    if args.only and not sweeps.cases(cfg, args.only):
        raise ConfigError(f"--only {' '.join(args.only)}: no sweep case's parameter contains "
                          f"it; the parameters are: "
                          f"{', '.join(sorted({c['parameter'] for c in sweeps.cases(cfg)}))}")
    outdir = _output_directory(args, cfg, "stability")
    if args.robin_weights:
        from partitioned.experiments import robin
        for scheme in args.schemes:
            robin.robin_weights_report(cfg, build_problem(cfg, scene), scheme, args.factors)
        return 0
    if not args.no_spectrum:
        rows = stability.analyse(cfg, build_problem(cfg, scene), schemes=args.schemes,
                                 dense_limit=args.dense_limit)
        if MPI.COMM_WORLD.rank == 0:
            print(stability.write_report(rows, outdir, cfg["scene"]["name"]))
            print(f"written: {outdir}/stability.md, stability.json, stability.png, spectrum_*.csv")
    if not args.no_sweep:
        rows = sweeps.run(args.config, args.overrides, outdir, steps=args.steps,
                          max_iterations=args.max_iterations, only=args.only, strategy_filter=keep)
        if MPI.COMM_WORLD.rank == 0:
            print(f"written: {outdir}/sweep.csv, sweep.md, sweep.png ({len(rows)} rows)")
    return 0


def cmd_keys(args) -> int:
    from partitioned.config import schema_tables
    tables = schema_tables(args.generator)
    wanted = [t for t in tables if not args.sections
              or any(t == s or t.startswith(f"{s}.") or t.startswith(f"{s} ") for s in args.sections)]
    if not wanted:
        raise ConfigError(f"no section {' '.join(args.sections)}; the sections: "
                          + ", ".join(dict.fromkeys(t.split(" ")[0] for t in tables)))
    for name in wanted:
        print(f"\n[{name}]\n\n| key | default | unit | what |\n|---|---|---|---|")
        for key, k in tables[name].items():
            choices = f" (one of {', '.join(map(str, k.choices))})" if k.choices else ""
            print(f"| `{key}` | `{k.default!r}` | {k.unit} | {k.doc}{choices} |")
    return 0


def cmd_convergence(args) -> int:
    from mpi4py import MPI
    from partitioned.experiments import protocol_convergence as pc
    if MPI.COMM_WORLD.size > 1:
        raise ConfigError("convergence launches its runs itself: start it on one process "
                          "(--processes N runs each protocol run on N)")
    outdir, runs = pc.plan(args.config, args.control, args.injections or (), args.overrides,
                           args.output, args.end_time, args.only)
    for r in runs:   # a directory of another run is refused before anything runs
        pc.state(r)
    if args.report_only:
        pc.write(outdir, runs)
        failed = 0
    else:
        failed = pc.run_all(outdir, runs, args.processes)
    print(f"written: {outdir}/report.md, summary.json, convergence.csv, convergence.png"
          + (f"; {failed} run(s) failed" if failed else ""))
    return 5 if failed else 0


def cmd_verify(args) -> int:
    from partitioned.experiments import verify
    verify.run(Path(args.output), args.levels, args.physics or verify.PHYSICS, args.modes or verify.MODES)
    print(f"tables and plots in {args.output}/")
    return 0


def _numbers(values) -> str:
    return " ".join(f"{v:g}" for v in values)


def main(argv=None) -> int:
    import inspect
    from partitioned.experiments import (protocol_convergence, stability, strategies, study,  # their
                                        sweeps, verify)   # defaults, for the help
    every = strategies.strategies()
    left_out = [st for st in every if strategies.not_by_default(st)]
    parser = _Parser(prog="partitioned", description=__doc__, epilog=_exit_code_text(),
                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--verbose", action="store_true",
                        help="show the form compiler's commands (default: one line while "
                        "forms compile, on the first run)")
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("check", help="validate a scene and print what will be built")
    _config_args(p)
    p.set_defaults(func=cmd_check)
    p = sub.add_parser("keys", help="every configuration key: its default, unit and meaning, "
                       "from the schema (markdown tables)")
    p.add_argument("sections", nargs="*", metavar="SECTION",
                   help="only these sections (e.g. time solver.loose geometry); default: all")
    p.add_argument("--generator", choices=GENERATORS,
                   help="geometry dimensions and options of this generator only")
    p.set_defaults(func=cmd_keys)
    p = sub.add_parser("mesh", help="mesh a scene: XDMF, PNG picture and report")
    _config_args(p)
    p.add_argument("--output", help="directory (default: <output.directory>/mesh)")
    p.set_defaults(func=cmd_mesh)
    p = sub.add_parser("run", help="run a scene end to end, or continue one (--resume)")
    p.add_argument("config", nargs="?", help="scene configuration (TOML); with --resume: "
                   "optional, checked against the checkpointed run's")
    _overrides_arg(p)
    p.add_argument("--resume", metavar="DIR", help="continue the run in DIR from its last checkpoint")
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("compare", help="monolithic vs partitioned variants on one scene")
    _config_args(p)
    p.add_argument("--steps", type=_at_least(1), default=None,
                   help="the first N steps of the scene (default: all of them)")
    p.add_argument("--variants", nargs="*", metavar="SCHEME/TYPE[:VALUE]",
                   help="e.g. serial/iqn-ils parallel/constant:0.3 serial/interface-newton:"
                   "matrix-free serial/loose; VALUE: omega, or interface Newton's jacobian "
                   "(default: the scene's [compare] variants, else interface Newton with both "
                   "Jacobians and the scene's own strategy, docs/study.md)")
    p.add_argument("--output", help="directory (default: <output.directory>/compare)")
    p.set_defaults(func=cmd_compare)
    p = sub.add_parser("study", help="error against run time: fine reference, monolithic "
                       "levels, every coupling strategy x tolerance (CSV, markdown, Pareto PNG)")
    _config_args(p)
    p.add_argument("--quick", action="store_true",
                   help=f"the short version: {study.QUICK_STEPS} steps, tolerance "
                   f"{_numbers(study.QUICK_TOLERANCES)}, every level one coarser "
                   "(see docs/study.md)")
    p.add_argument("--tolerances", type=_positive_number, nargs="+", metavar="TOL",
                   help=f"coupling tolerances (default {_numbers(study.TOLERANCES)}; --quick: "
                   f"{_numbers(study.QUICK_TOLERANCES)})")
    p.add_argument("--max-iterations", type=_at_least(1), default=None,
                   help="iteration cap per step of every partitioned run (default "
                   f"{study.MAX_ITERATIONS}; --quick: {study.QUICK_MAX_ITERATIONS}; the "
                   "config's solver.max_iterations is not used)")
    p.add_argument("--steps", type=_at_least(1), default=None,
                   help="simulated steps of the scene's dt (default: the scene's interval; "
                   f"--quick: {study.QUICK_STEPS})")
    p.add_argument("--strategies", nargs="*", metavar="PATTERN",
                   help="strategies whose name contains one of these, or 'all' (all "
                   f"{len(every)}; default: the {len(every) - len(left_out)} of the serial "
                   "scheme with one transmission on every interface, IQN-IMVJ left out, "
                   "docs/study.md)")
    p.add_argument("--budget", type=_positive_number, default=None, metavar="SECONDS",
                   help="CPU seconds after which a partitioned run is stopped (default "
                   f"{study.RUN_BUDGET_S:g}; --quick: {study.QUICK_RUN_BUDGET_S:g})")
    p.add_argument("--workers", type=_at_least(1), default=1,
                   help="worker processes the strategies are split over (default %(default)s)")
    p.add_argument("--refine", choices=study.REFINEMENTS, default="both",
                   help="what a level refines: mesh size and dt (both, default), the mesh size "
                   "only (space) or dt only (time; the loose schemes then run at every level, "
                   "their Robin weights frozen at the scene's dt; docs/study.md)")
    p.add_argument("--levels", type=int, nargs="+", metavar="L",
                   default=list(study.LEVELS),
                   help="monolithic levels (refined x 2^-L; default %(default)s; must hold 0, "
                   "the scene's own); the reference is one finer than the finest")
    p.add_argument("--report-only", action="store_true",
                   help="write the summary and figures again from the rows in --output")
    p.add_argument("--shard", help=argparse.SUPPRESS)  # I/N: one worker of --workers N
    p.add_argument("--output", help="directory (default: <output.directory>/study)")
    p.set_defaults(func=cmd_study)
    p = sub.add_parser("stability", help="interface spectrum per transmission x scheme with the "
                       "stability discs of constant relaxation, then a one-parameter sweep of stiff "
                       "and extreme cases, monolithic and every coupling strategy (CSV, markdown, PNG)")
    _config_args(p)
    schemes = list(SCHEMA["solver"]["scheme"].choices)
    p.add_argument("--schemes", nargs="*", choices=schemes, default=schemes,
                   help="spectrum and Robin weights: schemes (default: all)")
    p.add_argument("--no-spectrum", action="store_true", help="skip the interface spectrum")
    p.add_argument("--no-sweep", action="store_true", help="skip the parameter sweep")
    p.add_argument("--robin-weights", action="store_true",
                   help="only: the spectral radius over a range of Robin weights, and the best")
    p.add_argument("--factors", type=_positive_number, nargs="*", metavar="F",
                   help="--robin-weights: weights to try, as multiples of the default")
    p.add_argument("--steps", type=_at_least(1), default=sweeps.DEFAULT_STEPS,
                   help="sweep: steps per case (default %(default)s)")
    p.add_argument("--max-iterations", type=_at_least(1), default=None,
                   help=f"sweep: iteration cap per step (default {sweeps.DEFAULT_MAX_ITERATIONS})")
    p.add_argument("--strategies", nargs="*", metavar="PATTERN",
                   help="sweep: strategies whose name contains one of these, or 'all' "
                        "(default: the serial scheme with "
                        + ", ".join(f"{n.split('/')[1]} ({'Robin' if 'robin' in n else 'DN'})"
                                    if n.count("/") > 1 else
                                    f"the {n.split('/')[0]} loosely coupled scheme for {sweeps.LOOSE_STEPS} steps"
                                    for n in sweeps.DEFAULT_STRATEGIES) + ")")
    p.add_argument("--dense-limit", type=_at_least(1), default=stability.DENSE_LIMIT,
                   help="spectrum: largest interface size whose whole spectrum is computed "
                        "densely; above it the dominant eigenvalue only (default %(default)s)")
    p.add_argument("--only", nargs="*", metavar="PARAMETER",
                   help="cases whose parameter label contains one of these (e.g. nu c dt)")
    p.add_argument("--output", help="directory (default: <output.directory>/stability)")
    p.set_defaults(func=cmd_stability)
    p = sub.add_parser("convergence", help="the seed's protocol refined in space and in time "
                       "apart: each number's observed order, Richardson estimate and uncertainty "
                       "at the scene's mesh and dt (resumable; docs/model.md 6.4)")
    p.add_argument("config", help="the physiological protocol's configuration (TOML)")
    _overrides_arg(p, " of every run")
    p.add_argument("--control", metavar="CONFIG", help="the control run's configuration "
                   "(an injection of 0 mL); needed with --injections")
    p.add_argument("--injections", nargs="*", metavar="CONFIG",
                   help="injection configurations; their ICP rise vs the control is refined too")
    p.add_argument("--end-time", type=_positive_number, default=None, metavar="SECONDS",
                   help="end of the control and injection runs (default: one cycle after the "
                   "last injection's end, where the rise is read)")
    p.add_argument("--only", choices=tuple(protocol_convergence.DIRECTIONS), help="refine only the mesh "
                   "(space) or only dt (time)")
    p.add_argument("--processes", type=_at_least(1), default=1,
                   help="processes of each run (mpirun -n N; default %(default)s)")
    p.add_argument("--report-only", action="store_true",
                   help="write the tables again from the runs in --output")
    p.add_argument("--output", help="directory (default: <output.directory>/convergence of CONFIG)")
    p.set_defaults(func=cmd_convergence)
    p = sub.add_parser("verify", help="convergence studies of every subsolver: tables and plots")
    p.add_argument("--output", default="results/verify", help="directory (default %(default)s)")
    p.add_argument("--levels", type=_at_least(1),
                   default=inspect.signature(verify.run).parameters["levels"].default,
                   help="mesh refinements per study (default %(default)s)")
    p.add_argument("--physics", nargs="*", choices=verify.PHYSICS, help="default: all")
    p.add_argument("--modes", nargs="*", choices=verify.MODES, help="default: all")
    p.set_defaults(func=cmd_verify)
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:   # --help (0) or a usage error (2, one line on stderr)
        return int(exc.code or 0)
    args.argv = list(sys.argv[1:] if argv is None else argv)  # study --workers repeats it
    from foundation.blas import BlasThreadsError, pin_blas_threads
    from foundation.form_log import quiet_form_compiler
    quiet_form_compiler(args.verbose)
    try:  # the package import fell back to the default on a bad value: refuse it here
        pin_blas_threads()
    except BlasThreadsError as exc:
        print(f"partitioned: configuration error: {exc}", file=sys.stderr)
        return 2
    try:
        return args.func(args)
    except ConfigError as exc:
        _say(f"configuration error: {exc}")
        return 2
    except KeyboardInterrupt:  # also SIGTERM (timeloop.Terminated); the summary says where
        where = getattr(args, "results", None)
        _say("interrupted" + (f" (summary.md in {where}/ says at which step; `partitioned run "
                              f"--resume {where}` continues)"
                              if where is not None and (where / "summary.md").is_file() else ""))
        return 130
    except Exception as exc:
        from couplers import CouplingError
        from partitioned.checkpoint import CheckpointError
        from partitioned.stepping import SolutionBlowUp
        from partitioned.timeloop import OutputError
        if isinstance(exc, (CouplingError, SolutionBlowUp)):
            where = getattr(args, "results", None)
            what = "coupling failed" if isinstance(exc, CouplingError) else "solution blew up"
            _say(f"{what}: {exc}" + (f"; what was written is in {where}/ (summary.md says how "
                                     "the run ended)" if where is not None else ""))
            return 5
        if isinstance(exc, CheckpointError):
            _say(f"checkpoint error: {exc}")
            return 4
        if isinstance(exc, OutputError):
            _say(f"output error: {exc}")
            return 3
        raise


if __name__ == "__main__":
    sys.exit(main())
