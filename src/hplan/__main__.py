"""`hplan` and `python -m hplan`: the CLI. Its imports take about a second; a Ctrl-C during them ends as any
Ctrl-C does, in one line and exit 130, not in Python's traceback."""

import sys


def main() -> None:
    try:
        from hplan.cli import app
    except KeyboardInterrupt:
        sys.stderr.write("error: stopped by Ctrl-C before the command began: nothing was done\n")
        sys.exit(130)
    app(prog_name="hplan")


if __name__ == "__main__":
    main()
