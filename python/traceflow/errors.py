"""traceflow.TraceFlowError: the one exception type of the package (like grpcio's RpcError)."""


class TraceFlowError(Exception):
    """A TraceFlow call failed. ``code()`` is the gRPC status code name ("INVALID_ARGUMENT",
    "DEADLINE_EXCEEDED", "UNAVAILABLE", ...), ``details()`` the server's or library's message."""

    def __init__(self, code, details=""):
        super().__init__(f"{code}: {details}")
        self._code = str(code)
        self._details = str(details)

    def code(self):
        return self._code

    def details(self):
        return self._details

    def __reduce__(self):
        return (type(self), (self._code, self._details))


class InvalidArgumentError(TraceFlowError, ValueError):
    """INVALID_ARGUMENT from the package's pure-Python parts (TorchGuidance, NumpyGuidance): a
    TraceFlowError like every error of the package (``code()`` is "INVALID_ARGUMENT"), and a
    ValueError, so that code catching ValueError keeps working."""

    def __init__(self, details="", code="INVALID_ARGUMENT"):
        super().__init__(code, details)

    def __reduce__(self):
        return (type(self), (self.details(), self.code()))
