"""``make demo``: the stack (started if none answers), a DaISy record and an MCAP file uploaded, every
job kind run through the ``sysid`` CLI with its progress bar, a summary table, and the ``/ui`` address.

The address is ``SYSID_URL`` (default ``http://127.0.0.1:$SYSID_PORT``, port 8000). A stack this script
started keeps running until Ctrl-C (``DEMO_STOP=1``: stopped at the end), so the page can be looked at.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx

from sysid_client import Client

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
URL = os.environ.get("SYSID_URL") or f"http://127.0.0.1:{os.environ.get('SYSID_PORT', '8000')}"


def answering(url: str) -> bool:
    try:
        return httpx.get(url + "/readyz", timeout=2).status_code == 200
    except httpx.HTTPError:
        return False


def start_stack() -> subprocess.Popen:
    print(f"no service at {URL}: starting one (python -m service.run) ...", flush=True)
    env = {**os.environ, "SYSID_DATA_DIR": os.environ.get("SYSID_DATA_DIR", str(ROOT / "data"))}
    proc = subprocess.Popen([sys.executable, "-m", "service.run"], cwd=ROOT, env=env, start_new_session=True)
    deadline = time.monotonic() + 120
    while not answering(URL):
        if proc.poll() is not None or time.monotonic() > deadline:
            raise SystemExit("the stack did not come up (see the output above)")
        time.sleep(0.5)
    return proc


def sysid(*args: str) -> dict:
    """Run the CLI (its progress bar goes to the terminal) and return its --json document."""
    out = subprocess.run(
        [sys.executable, "-m", "sysid_client.cli", "--url", URL, "--json", *args],
        stdout=subprocess.PIPE,
        text=True,
        check=False,
    )
    if out.returncode not in (0, 1):
        raise SystemExit(f"sysid {' '.join(args)} exited {out.returncode}: {out.stdout}")
    return json.loads(out.stdout)


def headline(kind: str, result: dict) -> str:
    """One line of the result worth reading in a table."""
    if kind == "order_sweep":
        m = result.get("model", {})
        fit = m.get("fit_percent") or 0.0
        return f"order {result.get('selected_order')} ({result.get('criterion')}), fit {fit:.1f} %"
    if kind == "lp_check":
        d = result.get("detected_order", {})
        return f"detected order n={d.get('n')}, r={d.get('r')}"
    if kind == "closed_loop_subspace":
        modes = result.get("modes", [])
        return "modes " + ", ".join(f"{m.get('mean_frequency_hz', float('nan')):.3g} Hz" for m in modes)
    return ""


def main() -> int:
    stack = None if answering(URL) else start_stack()
    try:
        print(f"\nservice at {URL}\n")
        dryer = sysid(
            "upload",
            str(DATA / "daisy" / "dryer.dat"),
            "--names",
            "u,y",
            "--dt",
            "0.08",
            "--name",
            "daisy-dryer",
        )
        cart = sysid("upload", str(DATA / "mcap" / "cartpole_simulation_example.mcap"), "--name", "cartpole")
        print(
            f"uploaded {dryer['id']} (DaISy dryer, {dryer['n_samples']} samples) and {cart['id']} "
            f"(cart-pole MCAP, channels {', '.join(c['name'] for c in cart['channels'][:3])}, ...)"
        )
        with Client(URL) as c:  # a closed loop for the subspace kind: the library's simulated two-link arm
            from sysid.subspace.examples import two_link_arm

            arm = two_link_arm(0, snr=50, n_samples=3000)
            channels = {f"r{i}": arm.r[:, i] for i in range(2)} | {f"y{i}": arm.y[:, i] for i in range(4)}
            loop = c.upload(channels, dt=arm.dt, name="two-link-arm (simulated closed loop)")
        cart_u, cart_y = "/cartpole/state/cart_acceleration", "/cartpole/state/pole_angle"  # cart drives pole
        runs = [
            ("order_sweep", dryer, ["-u", "u", "-y", "y", "-p", "max_order=10"]),
            ("lp_check", dryer, ["-u", "u", "-y", "y", "-p", "p=4", "-p", "q=3", "-p", 'domain="discrete"']),
            ("order_sweep", cart, ["-u", cart_u, "-y", cart_y, "-p", "max_order=6"]),
            (
                "closed_loop_subspace",
                loop,
                ["-y", "y0,y1,y2,y3", "-r", "r0,r1", "-p", "order=4", "-p", "hankel_rows=10"],
            ),
        ]
        rows = []
        for kind, rec, opts in runs:
            print(f"\n$ sysid run {kind} --record {rec['id']} {' '.join(opts)} --wait")
            job = sysid("run", kind, "--record", rec["id"], *opts, "--wait")
            result = sysid("result", job["id"]) if job["status"] == "succeeded" else {}
            rows.append(
                (
                    kind,
                    rec.get("name") or rec["id"],
                    job["id"],
                    job["status"],
                    f"{job.get('elapsed_s') or 0:.2f}",
                    headline(kind, result),
                )
            )
        widths = [max(len(str(r[i])) for r in rows + [HEAD]) for i in range(len(HEAD))]
        print()
        for r in [HEAD, tuple("-" * w for w in widths), *rows]:
            print("  ".join(str(v).ljust(w) for v, w in zip(r, widths, strict=True)))
        print(
            f"\nLook at the results: {URL}/ui#job={rows[0][2]}   (all jobs: {URL}/ui, API docs: {URL}/docs)"
        )
        if stack is not None and os.environ.get("DEMO_STOP") != "1":
            print("The stack keeps running; Ctrl-C stops it.")
            stack.wait()
    except KeyboardInterrupt:
        pass
    finally:
        if stack is not None and stack.poll() is None:
            os.killpg(stack.pid, signal.SIGINT)
            stack.wait(60)
    return 0


HEAD = ("kind", "record", "job", "status", "seconds", "result")

if __name__ == "__main__":
    sys.exit(main())
