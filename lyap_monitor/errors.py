"""`UserError`: the one exception type that means "the user's input is wrong".

A file, spec, parameter, message, environment variable or name given by the
user that cannot be used raises a subclass of `UserError` at the place where
the input is checked.  The entry points (``lyap`` in `lyap_monitor.cli` and
the node executables' `lyap_monitor.nodes.shutdown.run`) catch only this type
and print its message as one line with exit status 2; every other exception
is a programming error and keeps its traceback.
"""


class UserError(Exception):
    """A problem with the user's input; its message is one line that names the input and the fix."""
