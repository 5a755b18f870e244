"""Errors that carry the gRPC status they are answered with."""

import errno
import os

import grpc


class ReplayError(Exception):
    """Base class: a request the server refuses, with a message naming the field."""

    code = grpc.StatusCode.INTERNAL


class InvalidArgument(ReplayError):
    code = grpc.StatusCode.INVALID_ARGUMENT


class FailedPrecondition(ReplayError):
    code = grpc.StatusCode.FAILED_PRECONDITION


class NotFound(ReplayError):
    code = grpc.StatusCode.NOT_FOUND


class ResourceExhausted(ReplayError):
    code = grpc.StatusCode.RESOURCE_EXHAUSTED


class DeadlineExceeded(ReplayError):
    code = grpc.StatusCode.DEADLINE_EXCEEDED


class Unavailable(ReplayError):
    code = grpc.StatusCode.UNAVAILABLE


_OUT_OF_SPACE = {errno.ENOSPC, errno.EDQUOT, errno.EFBIG, errno.EMFILE, errno.ENFILE}


def disk_error(what: str, error: OSError) -> ReplayError:
    """An I/O failure as a status: out of space or files -> RESOURCE_EXHAUSTED (retry once
    there is room); any other (EIO, ...) -> UNAVAILABLE. The message names the step and cause."""
    kind = ResourceExhausted if error.errno in _OUT_OF_SPACE else Unavailable
    return kind(f"{what}: {os.strerror(error.errno) if error.errno else error}")
