"""``python -m lib.simulate SPEC.yaml --out data/raw/<name> [--force] [--no-params]``."""
from __future__ import annotations

import argparse
import sys

from . import SpecError, simulate


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m lib.simulate",
                                 description="Render a synthetic crossing into a raw folder.")
    ap.add_argument("spec", help="bare scene spec YAML or params file with a 'scene' key")
    ap.add_argument("--out", default=None, help="raw folder to create (default data/raw/<name>)")
    ap.add_argument("--force", action="store_true", help="replace an existing raw folder")
    ap.add_argument("--no-params", action="store_true",
                    help="do not write params/<name>.yaml for a bare spec")
    ap.add_argument("-q", "--quiet", action="store_true")
    a = ap.parse_args(argv)
    try:
        out = simulate(a.spec, a.out, force=a.force, write_params=not a.no_params,
                       verbose=not a.quiet)
    except (SpecError, FileExistsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
