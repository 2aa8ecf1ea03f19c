"""`vtms-ecu fleet replay|calibrate|report`: many recordings at once on Dask distributed."""

from __future__ import annotations

import argparse
import contextlib
import sys
from pathlib import Path

from vtms_ecu.errors import ConfigError

#: The install extras the fleet commands need (the report: no Dask).
REQUIRES = ("offline", "parquet", "fleet")


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser("fleet", help="replay and calibrate many recordings on a Dask cluster")
    fleet = p.add_subparsers(dest="fleet_command", metavar="ACTION", required=True)

    r = fleet.add_parser("replay", help="one task per recording; a Parquet dataset + summary")
    _inputs(r)
    r.add_argument("--out", required=True, type=Path, help="results folder (shared storage)")
    r.add_argument(
        "--task",
        default="replay",
        help="per-recording task: replay (the service, as `vtms-ecu replay`; default), "
        "model (the model alone on the measured inputs, faster) or module:function",
    )
    r.add_argument("--rerun", action="store_true", help="redo recordings already complete")
    _cluster(r)
    r.set_defaults(run=run_replay, requires=REQUIRES)

    c = fleet.add_parser("calibrate", help="fit one vehicle file to many recordings")
    _inputs(c)
    c.add_argument("--validate", nargs="+", default=[], help="validation recordings or globs")
    c.add_argument("--out", required=True, type=Path, help="folder for report.json, the fit")
    c.add_argument("--dt", type=float, default=2.0, help="model step of the fit [s] (default 2)")
    c.add_argument("--rounds", type=int, default=2, help="rounds of the effect search")
    c.add_argument("--effects", help="comma-separated candidate effects (default: the library)")
    c.add_argument("--max-nfev", type=int, default=12, help="residual evaluations per fit")
    _cluster(c)
    c.set_defaults(run=run_calibrate, requires=REQUIRES)

    rp = fleet.add_parser("report", help="Markdown + PNG report of a fleet job")
    rp.add_argument("results", type=Path, help="folder of a `fleet replay` job")
    rp.add_argument("--calibration", type=Path, help="folder of a `fleet calibrate` run")
    rp.add_argument("--out", type=Path, help="report folder (default: RESULTS/report)")
    rp.add_argument("--title", default="")
    rp.set_defaults(run=run_report, requires=REQUIRES[:2])


def _inputs(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="*", help="recording files or globs")
    p.add_argument("--manifest", type=Path, help="CSV: path,vehicle,preset,tags,id")
    p.add_argument("--vehicle", help="vehicle file for rows without one (default: reference)")
    p.add_argument("--preset", help="import preset for files without one (default: by suffix)")


def _cluster(p: argparse.ArgumentParser) -> None:
    p.add_argument("--scheduler", help="address of a running scheduler, tcp://HOST:PORT")
    p.add_argument("--workers", type=int, help="LocalCluster worker processes (default: cores)")


def _specs(args: argparse.Namespace, inputs: list[str] | None = None):  # type: ignore[no-untyped-def]
    from vtms_ecu.fleet.spec import expand_inputs, read_manifest

    items = args.inputs if inputs is None else inputs
    specs = expand_inputs(items, args.preset, args.vehicle) if items else []
    if inputs is None and args.manifest:
        specs += read_manifest(args.manifest, args.preset, args.vehicle)
    if inputs is None and not specs:
        raise ConfigError("no recordings: give files, globs or --manifest")
    return specs


@contextlib.contextmanager
def _client(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    if args.log_level != "debug":  # Dask's start-up and shut-down chatter
        quiet_dask()
    try:
        from vtms_ecu.fleet.runner import fleet_client
    except ImportError as exc:  # pragma: no cover - without the extra
        raise ConfigError("fleet needs Dask: pip install 'vtms-ecu[fleet]'") from exc
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers: {args.workers} is not a positive number")
    cm = fleet_client(args.scheduler, args.workers)
    try:
        client = cm.__enter__()
    except (OSError, TimeoutError) as exc:
        where = f"--scheduler {args.scheduler}" if args.scheduler else "LocalCluster"
        raise ConfigError(f"{where}: cannot connect ({exc})") from exc
    try:
        yield client
    except BaseException:
        if not cm.__exit__(*sys.exc_info()):
            raise
    else:
        cm.__exit__(None, None, None)


def quiet_dask() -> None:
    """Dask sets levels on its own loggers (distributed.nanny, ...): quieten each of them."""
    import logging

    import distributed  # noqa: F401  (its logging configuration is applied on import)

    names = [n for n in logging.root.manager.loggerDict if n.split(".")[0] == "distributed"]
    for name in ("distributed", *names):
        logging.getLogger(name).setLevel(logging.WARNING)


def run_replay(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from vtms_ecu.fleet.runner import run_job

    specs = _specs(args)
    with _client(args) as client, tqdm(total=len(specs), unit="rec", file=sys.stderr) as bar:
        print(f"cluster: {client.scheduler.address}, {len(client.nthreads())} workers")

        def progress(done: int, total: int, row: dict[str, object]) -> None:
            bar.n = done
            bar.set_postfix_str(f"{row['recording']}: {row['status']}")
            bar.refresh()

        summary = run_job(client, specs, args.out, args.task, args.rerun, progress)
    ok = summary["status"] == "ok"
    reused = int(summary.get("reused", ok * False).fillna(False).astype(bool).sum())
    hours = summary.loc[ok, "duration_s"].sum() / 3600 if "duration_s" in summary else 0
    print(
        f"{int(ok.sum())} of {len(summary)} recordings ok ({reused} already complete), "
        f"{hours:.2f} recording-hours"
    )
    for _, row in summary[~ok].iterrows():
        print(f"failed: {row['recording']}: {row['reason']}")
    print(f"wrote {args.out / 'ticks'} and {args.out / 'summary.parquet'} (+ .csv)")
    return 0 if ok.all() else 1


def run_calibrate(args: argparse.Namespace) -> int:
    from vtms_ecu.fleet.calibrate import calibrate_fleet, split, write_results

    specs = _specs(args)
    if args.validate:
        validation = _specs(args, args.validate)
        ids = {s.id for s in validation}
        calibration = [s for s in specs if s.id not in ids]
    else:
        calibration, validation = split(specs)
    effects = tuple(e.strip() for e in args.effects.split(",")) if args.effects else None
    if effects:
        from vtms_ecu.model.effects import EFFECTS

        unknown = [e for e in effects if e not in EFFECTS]
        if unknown:
            raise ConfigError(
                f"--effects: unknown {', '.join(unknown)} (known: {', '.join(EFFECTS)})"
            )
    with _client(args) as client:
        try:
            result = calibrate_fleet(
                client,
                calibration,
                validation,
                dt_s=args.dt,
                rounds=args.rounds,
                effects=effects,
                max_nfev=args.max_nfev,
                progress=print,
            )
        except ValueError as exc:
            raise ConfigError(str(exc)) from exc
    report = write_results(result, args.out)
    assert result.errors is not None
    print(result.errors.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    for rid, reason in result.failed.items():
        print(f"left out: {rid}: {reason}")
    added = [e["name"] for e in report["effects_added"]]  # type: ignore[union-attr]
    print(f"effects added: {', '.join(added) or 'none'}; {result.evaluations} simulations")
    print(f"wrote {args.out / 'report.json'}, {args.out / 'errors.csv'}, {report['vehicle_file']}")
    return 0


def run_report(args: argparse.Namespace) -> int:
    from vtms_ecu.fleet.report import write_report
    from vtms_ecu.fleet.store import read_summary

    try:
        summary = read_summary(args.results)
    except OSError as exc:
        raise ConfigError(f"{args.results}: no fleet results ({exc})") from exc
    path = write_report(summary, args.out or args.results / "report", args.calibration, args.title)
    print(f"wrote {path}")
    return 0
