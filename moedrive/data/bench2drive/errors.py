"""The named failures of the Bench2Drive data path.

Every problem with a clip is a :class:`ClipError` subclass whose ``reason`` is the short code written to
``index_summary.json`` (``skipped[*].reason``) and whose message names the clip, the file, the key and the
value. The index skips and counts such clips; with ``strict`` it raises the first one instead.
"""

from __future__ import annotations

from typing import Any, ClassVar

from moedrive.errors import UserError


class Bench2DriveError(UserError):
    """Base class of every error raised by :mod:`moedrive.data.bench2drive` (one CLI line, exit status 2)."""


class ConfigError(Bench2DriveError, ValueError):
    """A dataset/index option is missing, unknown or out of range."""


class EmptySplitError(Bench2DriveError, ValueError):
    """A split selects no sample (for example: none of the validation clips is present)."""


class IndexFormatError(Bench2DriveError):
    """The files of a stored index are missing, unreadable or inconsistent with each other."""


class IndexIntegrityError(IndexFormatError):
    """An index or frame-cache file whose bytes differ from the sha256 recorded when it was written."""


class CorruptJpegError(Bench2DriveError, ValueError):
    """A camera frame is not a complete, decodable JPEG."""


class StaleFileError(Bench2DriveError, RuntimeError):
    """A file the index vouched for changed (size or modification time) after the index was built."""


_NO_VALUE: Any = object()  # "no value given" (a JSON null is a value worth naming)


class ClipError(Bench2DriveError):
    """A clip that cannot give correct samples.

    Args:
        clip: the clip folder name.
        detail: what is wrong, in words.
        path: the offending file, relative to the clip folder.
        key: the annotation key (or other field) involved.
        value: the offending value (``None`` is shown too: it is a JSON null).
    """

    reason: ClassVar[str] = "bad_clip"

    def __init__(
        self,
        clip: str,
        detail: str,
        *,
        path: str | None = None,
        key: str | None = None,
        value: Any = _NO_VALUE,
    ) -> None:
        self.clip = clip
        self.detail = detail
        self.path = path
        self.key = key
        self.has_value = value is not _NO_VALUE
        self.value = value if self.has_value else None
        super().__init__(self.message)

    @property
    def message(self) -> str:
        where = [f"file {self.path}"] if self.path else []
        if self.key is not None:
            where.append(f"key {self.key!r}")
        if self.has_value:
            where.append(f"value {self.value!r}")
        suffix = f" ({', '.join(where)})" if where else ""
        return f"clip {self.clip}: {self.reason}: {self.detail}{suffix}"

    def __reduce__(self) -> tuple[Any, ...]:  # so a scan worker process can hand the error back intact
        state = {"path": self.path, "key": self.key, "value": self.value, "has_value": self.has_value}
        return (type(self), (self.clip, self.detail), state)

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self.args = (self.message,)

    def to_json(self) -> dict[str, Any]:
        """The ``skipped`` entry of ``index_summary.json``."""
        entry: dict[str, Any] = {"clip": self.clip, "reason": self.reason, "detail": self.detail}
        if self.path is not None:
            entry["file"] = self.path
        if self.key is not None:
            entry["key"] = self.key
        if self.has_value:
            plain = self.value is None or isinstance(self.value, (int, str, bool))
            entry["value"] = self.value if plain else repr(self.value)
        return entry


class UnknownScenarioTypeError(ClipError):
    """The folder is not named ``<Type>_Town<XX>_Route<id>_Weather<id>``, or its type is in no subset."""

    reason = "unknown_type"


class TooFewFramesError(ClipError):
    """Fewer than 21 frames, or too few to give a single sample (GEMINUS' length rules)."""

    reason = "too_few_frames"


class MissingFrameError(ClipError):
    """No ``anno/`` folder, or a gap in the frame numbering."""

    reason = "missing_frame"


class CorruptAnnotationError(ClipError):
    """An annotation is a truncated/corrupt gzip, not JSON, not a JSON object, or nested too deep."""

    reason = "corrupt_annotation"


class MissingKeyError(ClipError):
    """An annotation lacks a key the samples need."""

    reason = "missing_key"


class BadValueError(ClipError):
    """A value that is not a finite number where one is needed (or an integer outside float range)."""

    reason = "bad_value"


class InvalidCommandError(ClipError):
    """``next_command`` is not a CARLA RoadOption (-1, 1..6)."""

    reason = "bad_command"


class NanHeadingError(ClipError):
    """``theta`` is NaN at a sample frame and ``nan_heading`` is ``"skip"`` (or the index is built
    strictly)."""

    reason = "nan_heading"


class ImplausibleValueError(ClipError):
    """A finite value no car can have: a position jump faster than any car, a speed or coordinate out of
    range."""

    reason = "implausible"


class IncompleteClipError(ClipError):
    """A clip whose writing was interrupted: a 0-byte file, or (recorder clips) no completed recording."""

    reason = "incomplete_clip"


class MalformedClipError(ClipError):
    """The clip's files are not laid out as files and folders can be read: a symlink loop, ``anno/`` that is a
    file, an image path that is a folder, a file the OS refuses to read."""

    reason = "malformed_clip"


class MissingImageError(ClipError):
    """A sample frame has no camera JPEG."""

    reason = "missing_image"


class CorruptImageError(ClipError):
    """A sample frame's JPEG is truncated or cannot be decoded."""

    reason = "corrupt_image"


class MissingTeacherError(ClipError):
    """Teacher targets are enabled but ``expert_assessment/`` (or a frame's npz) is missing."""

    reason = "missing_teacher"


class CorruptTeacherError(ClipError):
    """An ``expert_assessment`` npz is unreadable, has the wrong size, or holds non-finite values."""

    reason = "corrupt_teacher"
