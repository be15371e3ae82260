"""``python -m ttp --version``: the installed version; ``python -m ttp --info``: the version,
the optional extras that import, torch's build and thread count."""

import argparse
import importlib.util

from . import __version__
from ._optional import EXTRAS


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m ttp", description=__doc__)
    parser.add_argument("--version", action="version", version=f"ttp {__version__}")
    parser.add_argument("--info", action="store_true", help="print the environment ttp sees")
    args = parser.parse_args(argv)
    if not args.info:
        parser.print_help()
        return 0
    import torch

    print(f"ttp {__version__}")
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads")
    for module, (extra, distribution) in EXTRAS.items():
        found = importlib.util.find_spec(module) is not None
        print(f"{distribution:<24} {'installed' if found else 'missing'} (ttp[{extra}])")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
