"""traceflow.Client: every RPC of traceflow.v1.TraceBank through the C++ client.

Requests and replies are the protobuf messages generated from proto/traceflow/v1 at build
time (``traceflow.v1.tracebank_pb2``). A method takes either a request message or keyword
arguments of the request's fields (numpy arrays are accepted for Tensor fields), plus
``deadline_ms`` / ``retries`` overrides, and returns the reply message. The GIL is released
while the call waits; errors raise TraceFlowError with the gRPC code name.
"""

import numpy as np

from traceflow import _core
from traceflow.v1 import tensor_pb2, tracebank_pb2 as pb


def to_tensor(array, out=None):
    """A numpy array as a traceflow.v1.Tensor (float32, little-endian, row-major)."""
    a = np.ascontiguousarray(array, dtype="<f4")
    t = out if out is not None else tensor_pb2.Tensor()
    del t.shape[:]
    t.shape.extend(int(n) for n in a.shape)
    t.data = a.tobytes()
    return t


def from_tensor(tensor):
    """A traceflow.v1.Tensor as a read-only float32 numpy array of its shape (a view of the
    message's bytes, no further copy)."""
    shape = tuple(tensor.shape)
    return np.frombuffer(tensor.data, dtype="<f4").reshape(shape)


def _fill(message, fields):
    for name, value in fields.items():
        field = message.DESCRIPTOR.fields_by_name.get(name)
        if field is None:
            raise TypeError(f"{message.DESCRIPTOR.name} has no field '{name}'")
        if field.message_type is not None and field.message_type.full_name == "traceflow.v1.Tensor" \
                and isinstance(value, (np.ndarray, list, tuple)) and field.label != field.LABEL_REPEATED:
            to_tensor(value, getattr(message, name))
        elif field.label == field.LABEL_REPEATED:
            target = getattr(message, name)
            del target[:]
            if field.message_type is not None:
                for item in value:
                    if isinstance(item, dict):
                        _fill(target.add(), item)
                    else:
                        target.add().CopyFrom(item)
            else:
                target.extend(value)
        elif field.message_type is not None:
            if isinstance(value, dict):
                _fill(getattr(message, name), value)
            else:
                getattr(message, name).CopyFrom(value)
        else:
            setattr(message, name, value)
    return message


def _method(rpc, request_type, reply_type, doc):
    def call(self, request=None, *, deadline_ms=None, retries=None, **fields):
        if request is None:
            request = _fill(request_type(), fields)
        elif fields:
            raise TypeError("pass a request message or keyword fields, not both")
        payload = request.SerializeToString()
        reply = reply_type()
        reply.ParseFromString(self._core.rpc(rpc, payload, deadline_ms, retries))
        return reply
    call.__name__ = "".join("_" + c.lower() if c.isupper() else c for c in rpc).lstrip("_")
    call.__doc__ = f"TraceBank/{rpc}: {doc} Returns {reply_type.DESCRIPTOR.full_name}."
    return call


class Client:
    """A client of one tracebank-server. Thread-safe (calls from several threads take turns on
    its one socket; use one Client per thread for parallel calls)."""

    def __init__(self, endpoint="tcp://127.0.0.1:5555", deadline_ms=1000, retries=2, curve=None,
                 reconnect_interval_ms=10):
        # Replicas of one store (docs/operations.md §8): a list, or one comma-separated string.
        if not isinstance(endpoint, str):
            endpoint = ",".join(endpoint)
        curve = dict(curve or {})
        unknown = set(curve) - {"server_public_key_file", "client_secret_key_file", "client_public_key_file"}
        if unknown:
            raise TypeError(f"unknown curve keys: {sorted(unknown)}")
        self._core = _core.Client(endpoint, int(deadline_ms), int(retries),
                                  curve.get("server_public_key_file", ""),
                                  curve.get("client_secret_key_file", ""),
                                  curve.get("client_public_key_file", ""), int(reconnect_interval_ms))

    @property
    def endpoint(self):
        return self._core.endpoint

    @property
    def current_endpoint(self):
        """Where calls go now: the first endpoint, or another replica after a failover."""
        return self._core.current_endpoint

    @property
    def failovers(self):
        """How many times calls moved to another replica (the server was judged gone)."""
        return self._core.failovers

    def last_call(self):
        """Diagnostics of the last call: method, attempts, stale_replies, elapsed_us, ..."""
        return self._core.last_call()

    health = _method("Health", pb.HealthRequest, pb.HealthReply, "liveness.")
    get_info = _method("GetInfo", pb.GetInfoRequest, pb.GetInfoReply, "banks and counts.")
    get_stats = _method("GetStats", pb.GetStatsRequest, pb.GetStatsReply, "request counters and latencies.")
    create_bank = _method("CreateBank", pb.CreateBankRequest, pb.CreateBankReply, "creates a bank (admin).")
    import_traces = _method("ImportTraces", pb.ImportTracesRequest, pb.ImportTracesReply, "imports traces (admin).")
    open_session = _method("OpenSession", pb.OpenSessionRequest, pb.OpenSessionReply, "opens a session.")
    _close_session = _method("CloseSession", pb.CloseSessionRequest, pb.CloseSessionReply, "closes a session.")
    retrieve = _method("Retrieve", pb.RetrieveRequest, pb.RetrieveReply, "one query.")
    record_steps = _method("RecordSteps", pb.RecordStepsRequest, pb.RecordStepsReply,
                           "appends steps to a pending episode.")
    finish_episode = _method("FinishEpisode", pb.FinishEpisodeRequest, pb.FinishEpisodeReply, "labels an episode.")
    list_episodes = _method("ListEpisodes", pb.ListEpisodesRequest, pb.ListEpisodesReply,
                            "lists episodes (a page with offset / limit, counts when asked).")
    get_episode = _method("GetEpisode", pb.GetEpisodeRequest, pb.GetEpisodeReply,
                          "one episode, with its recorded steps when steps=True.")
    stack_round = _method("StackRound", pb.StackRoundRequest, pb.StackRoundReply, "stacks a round (admin).")
    pin_round = _method("PinRound", pb.PinRoundRequest, pb.PinRoundReply, "pins or unpins a round (admin).")
    fork_bank = _method("ForkBank", pb.ForkBankRequest, pb.ForkBankReply, "forks a bank (admin).")
    export_traces = _method("ExportTraces", pb.ExportTracesRequest, pb.ExportTracesReply, "reads whole traces.")
    backup = _method("Backup", pb.BackupRequest, pb.BackupReply, "online backup to a file on the server (admin).")
    verify = _method("Verify", pb.VerifyRequest, pb.VerifyReply, "integrity and invariants (admin).")

    def close_session(self, session_id, *, deadline_ms=None, retries=None):
        """TraceBank/CloseSession. Returns None (NOT_FOUND on a retry counts as closed)."""
        self._close_session(session_id=int(session_id), deadline_ms=deadline_ms, retries=retries)
