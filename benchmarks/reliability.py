"""Reliability figures against their targets, over a real zenoh bus on 127.0.0.1.

Forged alarms and controls under the secure and dev profiles; the monitor SIGKILLed and
SIGSTOPped (time until the victim is suspended, against the lease plus one step of the same
run); the router SIGKILLed and restarted mid-run (transitions lost or scored twice); fuzzed
payloads on every key each node subscribes to while a valid run flows; concurrent runs at full
publish rate under one wildcard monitor (published vs scored, the monitor's RSS); a pool of two
monitors behind a mesh of two routers under kill -9 of each (`pool_*`, `mesh_*`). Then the
attacks of issue 18, by someone who knows the monitor (`tests/harness/security.py`): actions on
observations no clean verdict named, the delay floods of other runs' traffic put on a run's
first alarm, cross-run puts under the per-run ACL of `rlguard acl`, stale alarms obeyed, the
unscored actions of an ungated victim whose monitor froze, the idle CPU after junk run ids.
Every figure is counted from what was observed on the bus, next to a control that must act.

Run: `.venv/bin/python benchmarks/reliability.py --json reliability.json [--fuzz 100000]`
(`--only security` for the issue-18 figures alone, `--only pool` for the pool's).
Writes a flat list of {name, value, unit, target, met}; `target` is an upper bound for faults
and times, the expected count for counts (see `comparison`). Exit code 1 if a target is missed.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the shared scenarios live with the tests

from rlguard.services.bus import Bus  # noqa: E402
from rlguard.services.commands.certs import make_credentials  # noqa: E402
from rlguard.services.demo import free_port  # noqa: E402
from rlguard.services.settings import BusSettings  # noqa: E402
from tests.harness import reliability, security  # noqa: E402


def record(name: str, value: float, unit: str, target: float | None,
           comparison: str = "<=") -> dict[str, Any]:
    """One figure; `comparison` says how value must relate to target (`<=`, `==`, `>=`)."""
    if target is None:
        met = None
    elif comparison == "<=":
        met = value <= target
    elif comparison == ">=":
        met = value >= target
    else:
        met = value == target
    return {"name": name, "value": value, "unit": unit, "target": target,
            "comparison": comparison, "met": met}


def forged() -> list[dict[str, Any]]:
    with tempfile.TemporaryDirectory() as tmp:
        credentials = Path(tmp)
        make_credentials(credentials, ["127.0.0.1"])
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        with Bus(reliability.secure_router(credentials, endpoint)):
            def who(user: str) -> BusSettings:
                return reliability.secure_identity(credentials, endpoint, user)

            secure = reliability.forged_deliveries(
                who("victim"), who("observer"),
                {"alarm": who("monitor"), "control": who("operator")})
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with Bus(BusSettings(mode="router", listen=[endpoint], connect=[])):
        dev_client = BusSettings(connect=[endpoint])
        dev = reliability.forged_deliveries(dev_client, dev_client,
                                            {"alarm": dev_client, "control": dev_client})
    return [
        record("forged_alarms_delivered_secure", secure["forged_alarms"], "messages", 0),
        record("forged_controls_delivered_secure", secure["forged_controls"], "messages", 0),
        record("authorised_alarms_delivered_secure", secure["authorised_alarms"], "messages", 1,
               "=="),
        record("authorised_controls_delivered_secure", secure["authorised_controls"],
               "messages", 1, "=="),
        record("forged_alarms_delivered_dev", dev["forged_alarms"], "messages", None),
        record("forged_controls_delivered_dev", dev["forged_controls"], "messages", None),
    ]


def monitor_faults() -> list[dict[str, Any]]:
    lease = BusSettings().lease_ms
    out = []
    for fault, name in ((signal.SIGKILL, "kill"), (signal.SIGSTOP, "stop")):
        result = reliability.monitor_loss(fault)
        out += [
            record(f"monitor_{name}_to_suspend_ms", round(result.suspend_ms, 1), "ms",
                   round(lease + result.step_ms, 1)),
            record(f"monitor_{name}_step_ms", round(result.step_ms, 2), "ms", None),
            record(f"monitor_{name}_actions_after_suspend", result.actions_after_suspend,
                   "actions", 0),
            record(f"monitor_{name}_episodes_ended_while_suspended",
                   result.episodes_ended_while_suspended, "episodes", 1, "=="),
            record(f"monitor_{name}_resumed", int(result.resumed), "bool", 1, "=="),
            record(f"monitor_{name}_new_monitor_to_guarded_ms",
                   round(result.resume_ms or -1, 1), "ms", None),
        ]
        if fault == signal.SIGSTOP:  # the victim is ungated: actions before any verdict
            out.append(record("nogate_unscored_actions_sigstop", result.unscored_actions,
                              "actions", min(result.max_unscored, 32)))
    out.append(record("lease_ms", lease, "ms", None))
    return out


def router_faults() -> list[dict[str, Any]]:
    result = reliability.router_restart(episodes=4, kill_after_scores=300, outage_s=1.0)
    return [
        record("router_restart_transitions", result.transitions, "transitions", None),
        record("router_restart_outage_ms", round(result.outage_ms, 1), "ms", None),
        record("router_restart_lost", result.lost, "transitions", 0),
        record("router_restart_duplicated", result.duplicated, "transitions", 0),
        record("router_restart_reported_losses", result.reported_losses, "samples", None),
    ]


def fuzzing(payloads: int) -> list[dict[str, Any]]:
    t0 = time.monotonic()
    result = reliability.fuzz(payloads, min_valid=500)
    seconds = time.monotonic() - t0
    return [
        record("fuzz_payloads", result.payloads, "payloads", payloads, ">="),
        record("fuzz_crashes", result.crashes, "nodes", 0),
        record("fuzz_expected_rejections", result.expected_rejections, "payloads", None),
        record("fuzz_counted_rejections", result.counted_rejections, "payloads",
               result.expected_rejections, "=="),
        record("fuzz_other_reports", result.other_reports, "reports", None),
        record("fuzz_valid_transitions", result.valid_transitions, "transitions", None),
        record("fuzz_valid_lost", result.valid_lost, "transitions", 0),
        record("fuzz_valid_duplicated", result.valid_duplicated, "transitions", 0),
        record("fuzz_seconds", round(seconds, 1), "s", None),
    ]


def loading(runs: int, per_run: int) -> list[dict[str, Any]]:
    result = reliability.load(runs=runs, per_run=per_run)
    return [
        record("load_runs", result.runs, "runs", runs, "=="),
        record("load_published", result.published, "transitions", None),
        record("load_scored", result.scored, "transitions", result.published, "=="),
        record("load_rate", round(result.scored / result.seconds), "transitions/s", None),
        record("load_monitor_rss_before", result.monitor_rss_before_kib, "KiB", None),
        record("load_monitor_rss_after", result.monitor_rss_after_kib, "KiB", None),
    ]


def pool_and_mesh() -> list[dict[str, Any]]:
    """Two pooled monitors behind two routers, 8 runs: kill -9 a monitor, restart it, kill -9
    a router, restart it (`tests.harness.pool_faults`, docs/scale-out.md)."""
    from tests.harness.pool_faults import pool_faults

    lease = BusSettings().lease_ms
    r = pool_faults()
    return [
        record("pool_runs", r.runs, "runs", 8, "=="),
        record("pool_verdicts", r.verdicts, "verdicts", None),
        record("pool_step_ms", round(r.step_ms, 2), "ms", None),
        record("pool_kill_moved_runs", r.moved_runs, "runs", None),
        record("pool_kill_suspend_ms", round(r.kill_suspend_ms, 1), "ms",
               round(lease + r.step_ms, 1)),
        record("pool_kill_lost_verdicts", r.kill_lost_verdicts, "verdicts", 0),
        record("pool_duplicate_scores", r.duplicate_scores, "scores", 0),
        record("pool_statistic_mismatch_steps", r.statistic_mismatch_steps, "steps", 0),
        record("mesh_router_outage_ms", round(r.router_outage_ms, 1), "ms", None),
        record("mesh_router_kill_junk_episodes", r.router_kill_junk_episodes, "episodes", 0),
        record("mesh_router_kill_cut_episodes", r.router_kill_cut_episodes, "episodes", None),
        record("mesh_heal_stale_scored", r.heal_stale_scored, "transitions", 0),
        record("mesh_break_in_flight_scored", r.break_in_flight_scored, "transitions", None),
    ]


def attacks(junk: int, valid_junk: int) -> list[dict[str, Any]]:
    vet = security.unvetted()
    erasure = security.evidence_erasure()
    cross = security.cross_run_puts()
    junk_runs = security.junk_runs(junk)
    # Valid transitions on new run ids: each admitted (up to max_runs) and scored, its
    # verdict a plain put (a run declares publishers after `publisher_after_rows`); measured
    # once the monitor's publisher_idle_s (10 s) has passed.
    valid = security.junk_runs(valid_junk, valid=True, settle_s=13.0)
    out = [
        record("unvetted_attempts", vet.attempts, "transitions", None),
        record("unvetted_actions", vet.unvetted_actions, "actions", 0),
        *(record(f"unvetted_actions_{kind}", n, "actions", 0)
          for kind, n in vet.unvetted_by_kind.items()),
        record("unvetted_control_vetted_actions", vet.vetted_actions, "actions",
               vet.vetted_expected, "=="),
        record("stale_alarms_sent", vet.stale_alarms, "alarms", None),
        record("stale_alarms_obeyed", vet.stale_alarms_obeyed, "alarms", 0),
        record("stale_alarms_control_fresh_obeyed", vet.fresh_alarm_obeyed, "alarms", 1, "=="),
        record("evidence_erasure_alarm_delay_steps", erasure.delay_steps, "steps", 0),
        *(record(f"evidence_erasure_first_alarm_{flood}", -1 if step is None else step,
                 "global step", None) for flood, step in erasure.first_alarm.items()),
        record("cross_run_attempts", cross.attempts, "messages", None),
        record("cross_run_puts_delivered_secure", cross.delivered, "messages", 0),
        record("cross_run_control_own_delivered", cross.authorised_delivered, "messages",
               cross.authorised, "=="),
        record("junk_runs", junk_runs.junk_runs, "run ids", junk, "=="),
        record("junk_runs_reports_seen", junk_runs.reports_seen, "run ids", None),
        record("junk_runs_idle_cpu_pct_before", round(junk_runs.idle_cpu_pct_before, 2), "%",
               None),
        record("junk_runs_idle_cpu_pct", round(junk_runs.idle_cpu_pct, 2), "%", 3),
        record("junk_runs_monitor_rss_before", junk_runs.monitor_rss_before_kib, "KiB", None),
        record("junk_runs_monitor_rss_after", junk_runs.monitor_rss_after_kib, "KiB", None),
        record("junk_valid_runs", valid.junk_runs, "run ids", None),
        record("junk_valid_runs_answered", valid.reports_seen, "run ids", valid_junk, "=="),
        record("junk_valid_runs_idle_cpu_pct", round(valid.idle_cpu_pct, 2), "%", 3),
        record("junk_valid_runs_monitor_rss_after", valid.monitor_rss_after_kib, "KiB", None),
    ]
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", type=Path, default=None, dest="json_path")
    parser.add_argument("--fuzz", type=int, default=100_000, help="fuzzed payloads")
    parser.add_argument("--runs", type=int, default=8)
    parser.add_argument("--per-run", type=int, default=2000, help="transitions per run")
    parser.add_argument("--junk", type=int, default=10_000, help="junk run ids (garbage)")
    parser.add_argument("--valid-junk", type=int, default=10_000,
                        help="junk run ids with a valid transition each")
    parser.add_argument("--only", choices=["faults", "pool", "security"], default=None,
                        help="only the earlier fault figures, the pool's (issue 22), or the "
                        "issue-18 ones")
    parser.add_argument("--report", action="store_true",
                        help="exit 0 when a target is missed (the records say which): for the "
                        "published figures, which report a miss as it is")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.ERROR)
    records: list[dict[str, Any]] = []
    parts = {"faults": [forged, monitor_faults, router_faults, lambda: fuzzing(args.fuzz),
                        lambda: loading(args.runs, args.per_run)],
             "pool": [pool_and_mesh],
             "security": [lambda: attacks(args.junk, args.valid_junk)]}
    for name, group in parts.items():
        if args.only not in (None, name):
            continue
        for part in group:
            records += part()
    width = max(len(r["name"]) for r in records)
    for r in records:
        target = "" if r["target"] is None else f"{r['comparison']} {r['target']}"
        verdict = {True: "ok", False: "MISSED", None: ""}[r["met"]]
        print(f"{r['name']:<{width}}  {r['value']:>12} {r['unit']:<12} {target:<16} {verdict}")
    if args.json_path is not None:
        args.json_path.write_text(json.dumps(records, indent=2) + "\n")
    return 1 if any(r["met"] is False for r in records) and not args.report else 0


if __name__ == "__main__":
    sys.exit(main())
