"""The one error base of the project's libraries: bad input from outside the program (no paper section).

Each package raises its own subclass (`encoder.sources.SourceError`, `protocol.ProtocolError`,
`protocol.session.SessionError`, `common.param_file.ParamFileError`, ...), so a caller can tell them apart;
only the programs' `common.cli.run` turns any of them into one line on stderr and exit status 2.
"""


class InputError(ValueError):
    """Bad input (a missing file, an unreadable video, no face, a malformed message or argument): the text
    says what and why in one line."""
