"""`python -m rlguard`: the `rlguard` command."""

from rlguard.services.cli import main

if __name__ == "__main__":
    raise SystemExit(main())
