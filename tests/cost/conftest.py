"""Make `import reducers` find the package, not the tests/reducers folder of the same name.

With `.venv/bin/pytest` (prepend import mode, no __init__.py files) tests/ is on sys.path, where the folder
tests/reducers would shadow the real package as a namespace package (the editable install's finder
comes after the path finder). Putting the checkout first fixes that, as tests/reducers/conftest.py does;
`pythonpath = ["."]` in pyproject's pytest options would make both redundant.
"""

import sys
from pathlib import Path

_ROOT = str(Path(__file__).resolve().parents[2])
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)
