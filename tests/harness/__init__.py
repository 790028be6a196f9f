"""Scenarios over a real loopback bus that tests and benchmarks share: faults (monitor loss,
router restart, fuzz, load), the issue-18 red team, the monitor pool's failover. Not part of
the installed package."""
