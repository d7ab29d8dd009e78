"""Typed errors. Each message says what went wrong, where, and what to do next."""

from __future__ import annotations


class PipelineError(Exception):
    """Base of every error the CLI turns into a one-line message and a non-zero exit."""

    exit_code = 1


class InputError(PipelineError):
    """A recording, folder or file cannot be read as what it claims to be."""

    exit_code = 3


class DamagedError(InputError):
    """A recording is truncated or damaged; salvage mode (`--salvage`) may keep its intact part.

    `path` is the recording (as the caller named it), so a stage can retry it in salvage mode.
    """

    def __init__(self, message: str, path: object = None) -> None:
        super().__init__(message)
        self.path = path


class DecodeError(InputError):
    """A message's bytes do not match its declared layout."""


class TopicError(InputError):
    """A required modality has no topic, or more than one candidate topic."""


class ConfigError(PipelineError):
    """Parameters or command-line options are inconsistent."""

    exit_code = 2


class FormatError(PipelineError):
    """A cached artefact (extracted file, shard, model) has the wrong version or schema."""

    exit_code = 4


class BusyError(PipelineError):
    """Another run of a stage is writing the same output directory."""

    exit_code = 5


class DiskFullError(PipelineError):
    """The disk (or quota) filled up while writing an output."""

    exit_code = 6
