"""
``sb3-meso`` console script: ``sb3-meso {train,enjoy,compare,report} ...``.

``--help`` and ``--version`` import nothing heavy (no torch): a command's module is imported only to run it.
"""

import difflib
import importlib
import sys

from sb3_meso.version import __version__

# command: (module whose main(argv) runs it, what it does)
COMMANDS = {
    "train": ("sb3_meso.train", "train with the RL Zoo (every zoo flag; --algo meso reads our hyperparams/meso.yml)"),
    "enjoy": ("sb3_meso.enjoy", "run a trained agent with the RL Zoo's enjoy"),
    "compare": ("sb3_meso.experiments.compare", "train a grid of algorithms x envs x seeds with the paper's measures"),
    "report": ("sb3_meso.experiments.report", "Markdown tables (95% CIs, IQM) and the paper's figures of a grid"),
}


def usage() -> str:
    lines = [f"usage: sb3-meso {{{','.join(COMMANDS)}}} [args...]  (sb3-meso COMMAND --help for its options)", ""]
    lines += [f"  {command:<8} {description}" for command, (_, description) in COMMANDS.items()]
    lines += ["", "  --version  print the version", "  --help     print this message"]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    """Dispatch to ``<module>.main(argv)``, the same entry that ``python -m <module>`` runs."""
    argv = sys.argv[1:] if argv is None else argv
    if argv and argv[0] == "--version":
        print(f"sb3-meso {__version__}")
        return
    if not argv or argv[0] in ("-h", "--help") or argv[0] not in COMMANDS:
        if argv and argv[0] not in ("-h", "--help"):
            close = difflib.get_close_matches(argv[0], list(COMMANDS), n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            sys.exit(f"{usage()}\nsb3-meso: unknown command {argv[0]!r}{hint}")
        print(usage())
        return
    command, *rest = argv
    importlib.import_module(COMMANDS[command][0]).main(rest)


if __name__ == "__main__":
    main()
