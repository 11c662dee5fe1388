"""Generate many items on Ray, locally or on a cluster: the command of the ``batch`` package
(``batch/cli.py`` says what it does; ``--help`` its flags)."""
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # first: this file's own folder would give "batch" to this file

from batch.cli import main  # noqa: E402

if __name__ == "__main__":
    sys.exit(main())
