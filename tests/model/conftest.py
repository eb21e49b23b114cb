"""Make `import reducers` find the package, not the test folder tests/reducers of the same name
(`.venv/bin/pytest` in prepend mode puts tests/ on sys.path; `python -m pytest` puts the checkout first)."""

import sys
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parents[2])
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)
