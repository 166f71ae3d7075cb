"""``sb3-meso`` console script: ``sb3-meso {train,enjoy,compare,report} ...``."""

import importlib
import sys

COMMANDS = {
    "train": "sb3_meso.train",
    "enjoy": "sb3_meso.enjoy",
    "compare": "sb3_meso.compare",
    "report": "sb3_meso.report",
}


def main(argv: list[str] | None = None) -> None:
    """Dispatch to ``sb3_meso.<command>.main(argv)``, the same entry that ``python -m sb3_meso.<command>`` runs."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        usage = f"usage: sb3-meso {{{','.join(COMMANDS)}}} [args...]"
        if argv and argv[0] not in ("-h", "--help"):
            sys.exit(f"{usage}\nsb3-meso: unknown command {argv[0]!r}")
        print(usage)
        return
    command, *rest = argv
    importlib.import_module(COMMANDS[command]).main(rest)


if __name__ == "__main__":
    main()
