"""The twinsync services (``python -m twinsync.services.<name>``) and the ``twinsync`` command."""

import time as _time

#: Unix ns when this package was first imported: for a service, the interpreter is up and its own imports begin
#: (``python -m`` imports the package first); the start-up timeline's ``python`` moment
# (twinsync.diagnostics.startup_trace)
PYTHON_UP_NS = _time.time_ns()
