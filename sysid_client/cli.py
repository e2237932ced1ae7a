"""The ``sysid`` command line, on ``sysid_client.Client``.

Exit codes (for scripts): 0 success; 1 a waited-for job failed or was canceled; 2 bad usage;
3 the service refused the request (a 4xx problem); 4 the service failed or could not be reached
(5xx, connection); 5 ``--timeout`` passed before the job finished.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any, TextIO

from sysid_client.client import TERMINAL, Client
from sysid_client.errors import ApiError

EXIT_OK, EXIT_JOB_FAILED, EXIT_USAGE, EXIT_REFUSED, EXIT_UNAVAILABLE, EXIT_TIMEOUT = range(6)


class ProgressBar:
    """A one-line progress bar on a terminal (fraction and stage of the job), plain lines elsewhere."""

    def __init__(self, stream: TextIO, job_id: str, width: int = 30) -> None:
        self.stream = stream
        self.job_id = job_id
        self.width = width
        self.tty = stream.isatty()
        self.last = ""

    def __call__(self, job: dict[str, Any]) -> None:
        fraction = float(job.get("progress", {}).get("fraction", 0.0))
        stage = job.get("progress", {}).get("stage", "")
        filled = round(fraction * self.width)
        attempt = f" (attempt {job['attempt']})" if job.get("attempt", 1) > 1 else ""
        line = (
            f"{self.job_id} [{'#' * filled}{'.' * (self.width - filled)}] {fraction * 100:5.1f}% "
            f"{job.get('status')}: {stage}{attempt}"
        )
        if line == self.last:
            return
        self.last = line
        if self.tty:
            self.stream.write("\r\x1b[2K" + line + ("\n" if job.get("status") in TERMINAL else ""))
        else:
            self.stream.write(line + "\n")
        self.stream.flush()


def _value(text: str) -> Any:
    """A ``--param`` value: JSON if it parses (``10``, ``0.5``, ``true``, ``[1,2]``), else the string."""
    try:
        return json.loads(text)
    except ValueError:
        return text


def _names(values: list[str] | None) -> list[str]:
    """Channel names from repeated and/or comma-separated options."""
    return [n.strip() for v in values or [] for n in v.split(",") if n.strip()]


def _params(pairs: list[str] | None, params_json: str | None) -> dict[str, Any]:
    params: dict[str, Any] = json.loads(params_json) if params_json else {}
    for pair in pairs or []:
        key, sep, value = pair.partition("=")
        if not sep or not key:
            raise SystemExit(f"sysid: --param takes NAME=VALUE, got {pair!r}")
        params[key.strip()] = _value(value)
    return params


class Output:
    """What a command prints: JSON (``--json``) or a short human text."""

    def __init__(self, as_json: bool) -> None:
        self.as_json = as_json

    def emit(self, doc: Any, text: str | None = None) -> None:
        if self.as_json or text is None:
            print(json.dumps(doc, indent=None if self.as_json else 2))
        else:
            print(text)


def _job_line(job: dict[str, Any]) -> str:
    p = job.get("progress") or {}
    line = f"{job['id']}  {job['kind']:<22} {job['status']:<10} {p.get('stage', '')}"
    if job.get("status") == "failed" and job.get("error"):
        line += f"\n    {job['error'].get('title')}: {job['error'].get('detail')}"
    return line


def _wait(client: Client, job: dict[str, Any], args: argparse.Namespace) -> tuple[dict[str, Any], int]:
    bar = None if args.quiet else ProgressBar(sys.stderr, job["id"])
    try:
        job = client.wait(job["id"], timeout=args.timeout, progress=bar)
    except TimeoutError as exc:
        print(f"sysid: {exc}", file=sys.stderr)
        return client.job(job["id"]), EXIT_TIMEOUT
    return job, EXIT_OK if job["status"] == "succeeded" else EXIT_JOB_FAILED


def cmd_upload(client: Client, args: argparse.Namespace, out: Output) -> int:
    options = {k: getattr(args, k) for k in ("names", "columns", "topics", "fields", "time_source")}
    rec = client.upload(
        args.file,
        name=args.name,
        dt=args.dt,
        t0=args.t0,
        time_column=args.time_column,
        resample=args.resample,
        **{k: v for k, v in options.items() if v},
    )
    chans = ", ".join(c["name"] for c in rec["channels"])
    out.emit(
        rec, f"{rec['id']}  {rec.get('name') or ''}  {rec['n_samples']} samples, dt {rec['dt']:g} s: {chans}"
    )
    return EXIT_OK


def cmd_run(client: Client, args: argparse.Namespace, out: Output) -> int:
    job = client.submit(
        args.kind,
        args.record,
        _names(args.inputs),
        _names(args.outputs),
        _names(args.references),
        _params(args.param, args.params_json),
        idempotency_key=args.idempotency_key,
        callback_url=args.callback_url,
    )
    code = EXIT_OK
    if args.wait:
        job, code = _wait(client, job, args)
    out.emit(job, _job_line(job))
    return code


def cmd_wait(client: Client, args: argparse.Namespace, out: Output) -> int:
    job, code = _wait(client, client.job(args.job_id), args)
    out.emit(job, _job_line(job))
    return code


def cmd_status(client: Client, args: argparse.Namespace, out: Output) -> int:
    job = client.job(args.job_id)
    out.emit(job, _job_line(job))
    return EXIT_OK


def cmd_jobs(client: Client, args: argparse.Namespace, out: Output) -> int:
    jobs = list(client.jobs(status=args.status, kind=args.kind, record_id=args.record))
    out.emit(jobs, "\n".join(_job_line(j) for j in jobs) or "(no jobs)")
    return EXIT_OK


def cmd_records(client: Client, args: argparse.Namespace, out: Output) -> int:
    recs = list(client.records())
    lines = [
        f"{r['id']}  {r.get('name') or '':<24} {r['n_samples']:>8} samples  dt {r['dt']:g}" for r in recs
    ]
    out.emit(recs, "\n".join(lines) or "(no records)")
    return EXIT_OK


def cmd_result(client: Client, args: argparse.Namespace, out: Output) -> int:
    out.emit(client.result(args.job_id))
    return EXIT_OK


def cmd_model(client: Client, args: argparse.Namespace, out: Output) -> int:
    out.emit(client.model(args.job_id))
    return EXIT_OK


def cmd_curves(client: Client, args: argparse.Namespace, out: Output) -> int:
    if args.name is None:
        listing = client.curves(args.job_id)
        lines = [
            f"{c['name']:<28} {c['n_points']:>8} points  {c['x_label']} vs {', '.join(c['series'])}"
            for c in listing
        ]
        out.emit(listing, "\n".join(lines))
    elif args.format == "csv":
        sys.stdout.write(client.curve_csv(args.job_id, args.name, max_points=args.max_points))
    else:
        print(json.dumps(client.curve_data(args.job_id, args.name, max_points=args.max_points)))
    return EXIT_OK


def cmd_artifacts(client: Client, args: argparse.Namespace, out: Output) -> int:
    if args.name is None:
        items = client.artifacts(args.job_id)
        out.emit(
            items, "\n".join(f"{a['name']:<32} {a['size']:>10} bytes" for a in items) or "(no artifacts)"
        )
        return EXIT_OK
    target = Path(args.output or args.name)
    data = client.artifact(args.job_id, args.name, target)
    out.emit({"name": args.name, "path": str(target), "size": len(data)}, f"{target} ({len(data)} bytes)")
    return EXIT_OK


def cmd_export(client: Client, args: argparse.Namespace, out: Output) -> int:
    target = Path(args.output or f"{args.job_id}.{args.format}")
    size = client.export(args.job_id, target, format=args.format)
    out.emit({"path": str(target), "size": size}, f"{target} ({size} bytes)")
    return EXIT_OK


def cmd_cancel(client: Client, args: argparse.Namespace, out: Output) -> int:
    job = client.cancel(args.job_id)
    out.emit(job, _job_line(job))
    return EXIT_OK


def cmd_delete(client: Client, args: argparse.Namespace, out: Output) -> int:
    for ident in args.ids:
        (client.delete_record if ident.startswith("rec_") else client.delete_job)(ident)
    out.emit({"deleted": args.ids}, "deleted " + " ".join(args.ids))
    return EXIT_OK


def cmd_kinds(client: Client, args: argparse.Namespace, out: Output) -> int:
    kinds = client.kinds()
    out.emit(kinds, "\n".join(f"{k['name']:<24} {k['summary']}" for k in kinds))
    return EXIT_OK


def cmd_webhook_secret(client: Client, args: argparse.Namespace, out: Output) -> int:
    secret = client.webhook_secret(rotate=args.rotate)
    out.emit(secret, secret["secret"])  # the secret alone: SECRET=$(sysid webhook-secret)
    return EXIT_OK


def cmd_batch(client: Client, args: argparse.Namespace, out: Output) -> int:
    from sysid_client.batch import load_manifest, run_manifest

    manifest = load_manifest(Path(args.manifest))
    state = Path(args.state) if args.state else Path(args.manifest).with_suffix(".state.json")
    summary = run_manifest(client, manifest, state, base_dir=Path(args.manifest).parent)
    code = EXIT_OK
    jobs = summary["jobs"]
    if args.wait:
        for entry in jobs:
            job, c = _wait(client, entry, args)
            entry.update(job)
            code = max(code, c)
    lines = [
        f"record {r['name']}: {r['id']} ({'reused' if r['reused'] else 'uploaded'})"
        for r in summary["records"]
    ]
    lines += [_job_line(j) for j in jobs]
    out.emit(summary, "\n".join(lines))
    return code


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="sysid",
        description="Command line of the sysid service (address: --url or $SYSID_URL; key: $SYSID_API_KEY).",
        epilog="exit codes: 0 ok, 1 job failed/canceled, 2 usage, 3 refused (4xx), 4 unavailable (5xx, "
        "no connection), 5 timeout",
    )
    p.add_argument("--url", help="service address (default $SYSID_URL or http://127.0.0.1:8000)")
    p.add_argument("--api-key", help="API key (default $SYSID_API_KEY)")
    p.add_argument("--json", action="store_true", help="print JSON documents (for piping)")
    p.add_argument("--retries", type=int, default=5, help="retries of a request that is safe to repeat")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def command(name: str, func: Any, help_: str) -> argparse.ArgumentParser:
        sp = sub.add_parser(name, help=help_, description=help_)
        sp.set_defaults(func=func)
        return sp

    def waiting(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("--timeout", type=float, help="give up waiting after this many seconds (exit 5)")
        sp.add_argument("--quiet", "-q", action="store_true", help="no progress bar")

    sp = command("upload", cmd_upload, "upload a record (.csv, .json, .mcap, or a .txt/.dat table)")
    sp.add_argument("file")
    sp.add_argument("--name", help="record name (default: the file name without suffix)")
    sp.add_argument("--dt", type=float, help="sample time (s) of a CSV without a time column")
    sp.add_argument("--t0", type=float, help="start time (s) of a CSV without a time column")
    sp.add_argument("--time-column", help="CSV: the time column (default time or t)")
    sp.add_argument("--resample", choices=["linear"], help="interpolate non-uniform time stamps")
    sp.add_argument("--names", help="tables: comma-separated channel names for the columns")
    sp.add_argument("--columns", help="tables: comma-separated channels to keep")
    sp.add_argument("--topics", help="MCAP: comma-separated topics to read")
    sp.add_argument("--fields", help="MCAP: comma-separated fields (or topic/field channels) to keep")
    sp.add_argument("--time-source", help="MCAP: log_time, publish_time or a message field")

    sp = command("run", cmd_run, "submit a job (and --wait for it with a progress bar)")
    sp.add_argument("kind", help="job kind (sysid kinds lists them)")
    sp.add_argument("--record", required=True, help="record id")
    sp.add_argument("--inputs", "-u", action="append", help="input channel(s), repeat or comma-separate")
    sp.add_argument("--outputs", "-y", action="append", help="output channel(s)")
    sp.add_argument("--references", "-r", action="append", help="reference channel(s) (closed loop)")
    sp.add_argument("--param", "-p", action="append", help="NAME=VALUE (VALUE as JSON if it parses)")
    sp.add_argument("--params-json", help="all params as one JSON object (--param entries override)")
    sp.add_argument("--idempotency-key", help="resubmitting with the same key returns the same job")
    sp.add_argument("--callback-url", help="the service POSTs the finished job here (signed)")
    sp.add_argument("--wait", "-w", action="store_true", help="wait for the job, showing its progress")
    waiting(sp)

    sp = command("wait", cmd_wait, "wait for a job, showing its progress")
    sp.add_argument("job_id")
    waiting(sp)
    command("status", cmd_status, "a job's status and progress").add_argument("job_id")
    sp = command("jobs", cmd_jobs, "list jobs (newest first)")
    sp.add_argument("--status")
    sp.add_argument("--kind")
    sp.add_argument("--record")
    command("records", cmd_records, "list records (newest first)")
    command("result", cmd_result, "a job's result document (JSON)").add_argument("job_id")
    command("model", cmd_model, "a job's identified model (JSON)").add_argument("job_id")
    sp = command("curves", cmd_curves, "list a job's curves, or print one (json or csv)")
    sp.add_argument("job_id")
    sp.add_argument("name", nargs="?")
    sp.add_argument("--format", choices=["json", "csv"], default="json")
    sp.add_argument("--max-points", type=int, help="thin to this many points (peaks kept)")
    sp = command("artifacts", cmd_artifacts, "list a job's artifacts, or download one")
    sp.add_argument("job_id")
    sp.add_argument("name", nargs="?")
    sp.add_argument("--output", "-o", help="file to write (default: the artifact's name)")
    sp = command("export", cmd_export, "download a job's export (MCAP for Foxglove)")
    sp.add_argument("job_id")
    sp.add_argument("--format", choices=["mcap"], default="mcap")
    sp.add_argument("--output", "-o", help="file to write (default JOB_ID.mcap)")
    command("cancel", cmd_cancel, "cancel a queued or running job").add_argument("job_id")
    command("delete", cmd_delete, "delete jobs (job_…) and records (rec_…)").add_argument("ids", nargs="+")
    command("kinds", cmd_kinds, "the job kinds and what they do")
    sp = command("webhook-secret", cmd_webhook_secret, "this tenant's webhook secret (the signatures' key)")
    sp.add_argument("--rotate", action="store_true", help="replace it with a new one first")

    sp = command("batch", cmd_batch, "upload the records and submit the jobs of a manifest (idempotent)")
    sp.add_argument(
        "manifest", help="YAML or JSON: {records: [{name, file, ...}], jobs: [{kind, record, ...}]}"
    )
    sp.add_argument("--state", help="where uploaded record ids are kept (default MANIFEST.state.json)")
    sp.add_argument("--wait", "-w", action="store_true", help="wait for every job")
    waiting(sp)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    out = Output(args.json)
    try:
        with Client(args.url, args.api_key, retries=args.retries) as client:
            return args.func(client, args, out)
    except ApiError as exc:
        print(f"sysid: {exc}", file=sys.stderr)
        if args.json:
            print(
                json.dumps(
                    {
                        "error": {
                            "status": exc.status,
                            "title": exc.title,
                            "detail": exc.detail,
                            "errors": exc.errors,
                        }
                    }
                )
            )
        if exc.status is None or exc.status >= 500:
            return EXIT_UNAVAILABLE
        return EXIT_REFUSED
    except (OSError, ValueError) as exc:
        print(f"sysid: {exc}", file=sys.stderr)
        return EXIT_USAGE


if __name__ == "__main__":
    sys.exit(main())
