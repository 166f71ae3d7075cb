"""``python -m sb3_meso.experiments.report``: ``sb3-meso report``."""

from sb3_meso.experiments.report.cli import main

if __name__ == "__main__":
    main()
