"""Errors that carry the gRPC status they are answered with."""

import grpc


class ReplayError(Exception):
    """Base class: a request the server refuses, with a message naming the field."""

    code = grpc.StatusCode.INTERNAL


class InvalidArgument(ReplayError):
    code = grpc.StatusCode.INVALID_ARGUMENT


class FailedPrecondition(ReplayError):
    code = grpc.StatusCode.FAILED_PRECONDITION


class ResourceExhausted(ReplayError):
    code = grpc.StatusCode.RESOURCE_EXHAUSTED


class DeadlineExceeded(ReplayError):
    code = grpc.StatusCode.DEADLINE_EXCEEDED


class Unavailable(ReplayError):
    code = grpc.StatusCode.UNAVAILABLE
