import sys

from ._native import run


def main() -> None:
    sys.exit(run(["afro", *sys.argv[1:]]))


if __name__ == "__main__":
    main()
