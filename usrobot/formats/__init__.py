"""File formats of the field: PLUS sequence files, PLUS device-set XML, 3D Slicer transforms, image volumes.

Everything in these files is in millimetres and pixels (PLUS's and Slicer's units); usrobot converts to SI at
this boundary only. A malformed file is a :class:`FormatError`: one line naming the file and the field, exit
code 2 on the command line.
"""

from __future__ import annotations

from usrobot.interfaces import ConfigError


class FormatError(ConfigError):
    """A file that cannot be read as what it claims to be: ``file error: FILE: field: reason``."""

    def one_line(self) -> str:
        return f"file error: {self.file or '<file>'}: {self.key_path or '<header>'}: {self.reason}"
