"""Clients of the G-RL server: one interface, :class:`Client`, over gRPC (:class:`GrpcClient`)
and Zenoh (:class:`ZenohClient`), carrying the messages of ``proto/grl/v1/grl.proto``.

Every method takes and returns the generated protobuf messages (``grl_client.pb``), or builds
the request from keyword arguments. A server refusal raises the typed
:class:`~grl_client.errors.StatusError` subclass of its code with the server's message; no
answer within ``timeout`` raises :class:`~grl_client.errors.TransportError`.

Zenoh mirrors the Rust ``grl_client::zenoh::ZenohClient``: a client-mode zenoh session connected
to the given endpoints with multicast scouting off; each call is a ``get`` on
``grl/v1/<op>`` (session-less ops) or ``grl/v1/sessions/<session_id>/<op>`` (the ops whose
``(grl.v1.rpc).per_session`` option is set, :data:`PER_SESSION_OPS`) whose payload is the encoded request. A
success reply carries the encoded response; an error reply an encoded ``grl.v1.Error``. When
several servers share a router: per-session ops keep the first reply that is not ``NOT_FOUND``;
``create_session`` keeps the first success and closes duplicates; ``list_sessions``,
``act_batch`` and ``checkpoint`` merge the replies.

Security (docs/security.md): ``tls_ca=`` (the server's CA, PEM path) turns TLS on, ``tls_cert=``
/ ``tls_key=`` add a client certificate for servers that require one, and ``token=`` authenticates:
over gRPC as ``authorization: Bearer <token>``, over Zenoh as a signed attachment (the token
never travels) with only signed replies accepted (see :mod:`grl_client.auth`).

Each client counts its calls per operation in :attr:`Client.calls` (a
``collections.Counter``), so a caller can check how many round trips it made.
"""

from __future__ import annotations

import collections
import logging
import re
import threading
from typing import Iterable, Sequence

from . import auth, errors
from ._gen import grl_pb2 as pb

_log = logging.getLogger(__name__)

#: Seconds a call waits for its answer unless told otherwise (the Rust clients' default).
DEFAULT_TIMEOUT = 10.0

PREFIX = "grl/v1"


def _snake(name: str) -> str:
    return re.sub(r"(?<!^)([A-Z])", r"_\1", name).lower()


_SERVICE = pb.DESCRIPTOR.services_by_name["GrlService"]


def _rpcs() -> dict:
    """Every RPC of ``grl.v1.GrlService`` as ``{op: (gRPC name, RpcRules, idempotency level)}``,
    read from the proto's descriptor (its method options are the one place these facts live, as
    for the Rust crates)."""
    out = {}
    for method in _SERVICE.methods:
        options = method.GetOptions()
        out[_snake(method.name)] = (method.name, options.Extensions[pb.rpc], options.idempotency_level)
    return out


#: ``{op: (gRPC name, RpcRules, idempotency level)}`` for every RPC, from the proto.
RPCS = _rpcs()
#: ``{op: (request class, response class)}`` for every RPC, from the proto.
MESSAGES = {
    _snake(m.name): (getattr(pb, m.input_type.name), getattr(pb, m.output_type.name)) for m in _SERVICE.methods
}
#: The calls that name one session (Zenoh key ``grl/v1/sessions/<id>/<op>``): ``(grl.v1.rpc).per_session``.
PER_SESSION_OPS = frozenset(op for op, (_, rules, _) in RPCS.items() if rules.per_session)


def zenoh_key(op: str, session_id: str = "") -> str:
    """The Zenoh key of ``op`` (see ``proto/src/keys.rs``)."""
    if op in PER_SESSION_OPS:
        return f"{PREFIX}/sessions/{session_id}/{op}"
    return f"{PREFIX}/{op}"


def act_request(
    session_id: str,
    episode_id: str = "",
    step: int = 0,
    tangent_action: Sequence[float] | None = None,
    state: Sequence[pb.ManifoldPoint] | None = None,
    discrete_state: int | None = None,
    reference: Sequence[pb.ManifoldPoint] | None = None,
    wait_ms: int = 0,
) -> pb.ActRequest:
    """An ``ActRequest`` from plain values (``tangent_action`` as floats). ``wait_ms``: a start
    (no ``episode_id``) may wait that long on the server for a candidate while every one is in
    flight, instead of raising ``Unavailable`` at once."""
    req = pb.ActRequest(session_id=session_id, episode_id=episode_id, step=int(step), wait_ms=int(wait_ms))
    if tangent_action is not None:
        req.tangent_action.extend(float(v) for v in tangent_action)
    if state:
        req.state.extend(state)
    if discrete_state is not None:
        req.discrete_state = int(discrete_state)
    if reference:
        req.reference.extend(reference)
    return req


def return_request(
    session_id: str, episode_id: str, episode_return: float | None = None, rewards: Sequence[float] | None = None
) -> pb.ReportReturnRequest:
    """A ``ReportReturnRequest``: the episode's return, or (when None) the sum of ``rewards``."""
    req = pb.ReportReturnRequest(session_id=session_id, episode_id=episode_id)
    if episode_return is not None:
        req.episode_return = float(episode_return)
    if rewards is not None:
        req.rewards.extend(float(r) for r in rewards)
    return req


class Client:
    """The server's operations; subclasses implement :meth:`_call`."""

    def __init__(self) -> None:
        self.calls: collections.Counter[str] = collections.Counter()
        self._lock = threading.Lock()

    # -- plumbing ------------------------------------------------------------------------
    def _call(self, op: str, session_id: str, request, response_type):  # pragma: no cover
        raise NotImplementedError

    def _count(self, op: str) -> None:
        with self._lock:
            self.calls[op] += 1

    def close(self) -> None:
        """Releases the connection."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- operations ----------------------------------------------------------------------
    def call(self, op: str, request):
        """Any RPC by its snake-case name (``"act"``, ``"record_steps"``, ...) with its request
        message; returns its response message. Every RPC is also a method of the same name: the
        ones below have friendlier signatures, the others (generated from the proto, see
        :func:`_generated_method`) take the request, or its fields as keywords."""
        if op not in MESSAGES:
            raise ValueError(f"{op!r} is not an RPC of grl.v1.GrlService (one of {', '.join(RPCS)})")
        request_type, response_type = MESSAGES[op]
        if not isinstance(request, request_type):
            raise TypeError(f"{op}: the request is a {type(request).__name__}, not a {request_type.__name__}")
        session_id = request.session_id if op in PER_SESSION_OPS else ""
        return self._call(op, session_id, request, response_type)

    def create_session(self, spec: pb.SessionSpec) -> pb.SessionInfo:
        """Creates a session; returns its info (``session_id``, ``action_dim``, ...)."""
        return self._call("create_session", "", pb.CreateSessionRequest(spec=spec), pb.CreateSessionResponse).session

    def get_session(self, session_id: str) -> pb.SessionInfo:
        return self._call("get_session", session_id, pb.GetSessionRequest(session_id=session_id), pb.GetSessionResponse).session

    def list_sessions(self) -> list[pb.SessionInfo]:
        return list(self._call("list_sessions", "", pb.ListSessionsRequest(), pb.ListSessionsResponse).sessions)

    def close_session(self, session_id: str) -> pb.SessionInfo:
        return self._call("close_session", session_id, pb.CloseSessionRequest(session_id=session_id), pb.CloseSessionResponse).session

    def act(self, request: pb.ActRequest | None = None, **kwargs) -> pb.ActResponse:
        """One step: ``act(pb.ActRequest(...))`` or ``act(session_id=..., tangent_action=...)``
        (keywords of :func:`act_request`)."""
        if request is None:
            request = act_request(**kwargs)
        return self._call("act", request.session_id, request, pb.ActResponse)

    def act_batch(self, requests: Iterable[pb.ActRequest]) -> list[pb.ActResult]:
        """Many steps in one round trip; one ``ActResult`` (response or error) per request, in
        order. Use :func:`unwrap_result` to turn an item into its response or exception."""
        req = pb.ActBatchRequest(requests=list(requests))
        return list(self._call("act_batch", "", req, pb.ActBatchResponse).results)

    def report_and_act(
        self, returns: Iterable[pb.ReportReturnRequest], requests: Iterable[pb.ActRequest]
    ) -> tuple[list[pb.ReturnResult], list[pb.ActResult]]:
        """One ``ActBatch`` round trip that first reports ``returns`` (each as ``ReportReturn``,
        in order: a report that completes a generation updates the learner before the steps act)
        and then acts ``requests``. One result per item of each, in order (:func:`unwrap_result`
        turns an item into its response or typed exception); with no ``requests`` it is a batched
        ``ReportReturn``."""
        req = pb.ActBatchRequest(requests=list(requests), returns=list(returns))
        resp = self._call("act_batch", "", req, pb.ActBatchResponse)
        if len(resp.returns) != len(req.returns) or len(resp.results) != len(req.requests):
            # A server older than `ActBatchRequest.returns` ignores the field: say so, never
            # lose the returns silently.
            raise errors.DecodeError(
                f"act_batch: {len(resp.returns)} return results for {len(req.returns)} returns and "
                f"{len(resp.results)} results for {len(req.requests)} requests (a server without batched returns?)"
            )
        return list(resp.returns), list(resp.results)

    def report_return(
        self,
        session_id: str,
        episode_id: str,
        episode_return: float | None = None,
        rewards: Sequence[float] | None = None,
    ) -> pb.ReportReturnResponse:
        """Closes an episode with its return (the sum of ``rewards`` when ``episode_return`` is
        None)."""
        req = return_request(session_id, episode_id, episode_return, rewards)
        return self._call("report_return", session_id, req, pb.ReportReturnResponse)

    def echo(self, payload: bytes = b"") -> bytes:
        """An empty round trip (the benchmark floor)."""
        return self._call("echo", "", pb.EchoRequest(payload=payload), pb.EchoResponse).payload


def _generated_method(op: str):
    """``Client.<op>(request=None, **fields)``: the RPC ``op`` with its request message (or one
    built from ``fields``), returning its response message — for every RPC without a hand-written
    method, so that a new RPC in the proto is callable from Python without an edit here."""
    grpc_name, rules, _ = RPCS[op]
    request_type, response_type = MESSAGES[op]

    def method(self, request=None, **fields):
        if request is None:
            request = request_type(**fields)
        elif fields:
            raise TypeError(f"{op}: give the request or its fields, not both")
        return self.call(op, request)

    method.__name__ = method.__qualname__ = op
    method.__doc__ = (
        f"``{grpc_name}`` (generated from the proto): takes a ``{request_type.__name__}`` (or its fields "
        f"as keywords), returns a ``{response_type.__name__}``; least role "
        f"{pb.Role.Name(rules.role).removeprefix('ROLE_').lower()}."
    )
    return method


for _op in RPCS:
    if not hasattr(Client, _op):
        setattr(Client, _op, _generated_method(_op))


def unwrap_result(result, op: str = "act_batch"):
    """The response of one ``ActBatch`` item (an ``ActResult`` or a ``ReturnResult``), or its
    typed exception."""
    which = result.WhichOneof("result")
    if which == "response":
        return result.response
    if which == "error":
        raise errors.from_proto(result.error, op)
    raise errors.DecodeError(f"{op}: a {type(result).__name__} with neither response nor error")


# ---------------------------------------------------------------------------------------------
# gRPC


class GrpcClient(Client):
    """A client over gRPC (``grl.v1.GrlService``) at ``address`` (``host:port``)."""

    def __init__(
        self,
        address: str,
        timeout: float = DEFAULT_TIMEOUT,
        max_message_bytes: int = 4 * 1024 * 1024,
        *,
        tls_ca: str | None = None,
        tls_cert: str | None = None,
        tls_key: str | None = None,
        tls_domain: str | None = None,
        token: str | None = None,
    ) -> None:
        import grpc

        super().__init__()
        self._grpc = grpc
        self.address = address
        self.timeout = float(timeout)
        options = [
            ("grpc.max_send_message_length", max_message_bytes),
            ("grpc.max_receive_message_length", max_message_bytes),
            # Loopback workers: no proxy, and Nagle off is gRPC's default already.
            ("grpc.enable_http_proxy", 0),
        ]
        if (tls_cert is None) != (tls_key is None):
            raise ValueError("tls_cert and tls_key go together")
        if tls_ca is not None:
            def read(path: str | None) -> bytes | None:
                if path is None:
                    return None
                with open(path, "rb") as f:
                    return f.read()

            creds = grpc.ssl_channel_credentials(root_certificates=read(tls_ca), private_key=read(tls_key), certificate_chain=read(tls_cert))
            if tls_domain:
                options.append(("grpc.ssl_target_name_override", tls_domain))
            self._channel = grpc.secure_channel(address, creds, options=options)
        elif tls_cert is not None:
            raise ValueError("a client certificate needs tls_ca (the server's CA)")
        else:
            self._channel = grpc.insecure_channel(address, options=options)
        self._metadata = (("authorization", f"Bearer {token}"),) if token else None
        # One callable per RPC, by the path and message types the descriptor names (no
        # generated stub module: a new RPC needs nothing here).
        self._methods = {
            op: self._channel.unary_unary(
                f"/{_SERVICE.full_name}/{grpc_name}",
                request_serializer=lambda m: m.SerializeToString(),
                response_deserializer=MESSAGES[op][1].FromString,
            )
            for op, (grpc_name, _, _) in RPCS.items()
        }

    def _error(self, op: str, e) -> errors.GrlError:
        """The typed exception for a ``grpc.RpcError`` (a ``grpc.Call`` with code/details)."""
        code = e.code()
        details = e.details() or ""
        if code == self._grpc.StatusCode.DEADLINE_EXCEEDED:
            return errors.TransportError(f"{op}: no answer from {self.address} within {self.timeout} s")
        lowered = details.lower()
        if code == self._grpc.StatusCode.UNAVAILABLE and any(w in lowered for w in ("connect", "unreachable", "handshake", "ssl", "certificate")):
            return errors.TransportError(f"{op}: cannot reach {self.address}: {details}")
        bin_details = next((v for k, v in (e.trailing_metadata() or ()) if k == "grpc-status-details-bin"), None)
        return errors.from_details(code.value[0], details, bin_details, op)

    def _call(self, op, session_id, request, response_type):
        self._count(op)
        method = self._methods[op]
        try:
            return method(request, timeout=self.timeout + start_wait(op, request), metadata=self._metadata)
        except self._grpc.RpcError as e:
            raise self._error(op, e) from None

    def close(self) -> None:
        self._channel.close()


def start_wait(op: str, request) -> float:
    """How much longer than its timeout a call waits for its answer, in seconds: an ``act``
    start's ``wait_ms`` (the server may wait that long for a candidate before it answers)."""
    if op == "act" and not request.episode_id:
        return request.wait_ms / 1000.0
    return 0.0


# ---------------------------------------------------------------------------------------------
# Zenoh

_ENDPOINT = re.compile(r"^(tcp|tls)/(\[[0-9a-fA-F:]+\]|[A-Za-z0-9.\-]+):([0-9]{1,5})$")
_BAD_SESSION_ID = re.compile(r"[/*$?#]")


def _check_endpoint(endpoint: str, tls: bool = False) -> None:
    m = _ENDPOINT.match(endpoint)
    if not m or not (1 <= int(m.group(3)) <= 65535):
        raise errors.TransportError(f"bad zenoh endpoint '{endpoint}': expected tcp/<host>:<port> with a port in 1..=65535")
    if m.group(1) == "tls" and not tls:
        raise errors.TransportError(f"zenoh endpoint '{endpoint}': tls/ needs tls_ca (the server's CA)")


def _merge_items(answers: list) -> list:
    """Item i of several servers' equally long answers: the first that is not ``NOT_FOUND``
    (that of the server holding its session), else the first server's."""
    def found(r) -> bool:
        return not (r.WhichOneof("result") == "error" and r.error.code == errors.NOT_FOUND)

    return [next((r for r in row if found(r)), row[0]) for row in zip(*answers)]


def _holder_gone(key: str, session: str, what: str) -> errors.TransportError:
    """Only servers that do not hold ``session`` (one this client saw held) answered ``key``."""
    return errors.TransportError(
        f"no server holding {session} answered {key} (the servers that answered do not hold it; "
        f"its server may be down, cut off or failing over, and may have acted on the {what})"
    )


def _not_held_item(r) -> bool:
    """An ``ActBatch`` item's ``NOT_FOUND`` from a server that does not hold its session."""
    return r.WhichOneof("result") == "error" and r.error.code == errors.NOT_FOUND and r.error.session_unknown


class _NotHeld:
    """A ``NOT_FOUND`` from a server that says it does not hold the session
    (``Error.session_unknown``): not an answer about the session itself."""

    __slots__ = ("error", "moved")

    def __init__(self, error: Exception, moved: bool = False) -> None:
        self.error = error
        #: ``Error.session_moved``: the server was routed the query as the session's owner.
        self.moved = moved


#: Session ids a Zenoh client remembers having seen held, at most.
KNOWN_SESSIONS = 4096


class ZenohClient(Client):
    """A client over Zenoh, connected in client mode to ``endpoints`` (e.g.
    ``["tcp/127.0.0.1:7447"]``, a server in peer/router mode or a zenoh router); multicast
    scouting off, nothing listened on."""

    def __init__(
        self,
        endpoints: str | Sequence[str],
        timeout: float = DEFAULT_TIMEOUT,
        *,
        tls_ca: str | None = None,
        tls_cert: str | None = None,
        tls_key: str | None = None,
        token: str | None = None,
    ) -> None:
        import json

        import zenoh

        super().__init__()
        if isinstance(endpoints, str):
            endpoints = [endpoints]
        endpoints = list(endpoints)
        if not endpoints:
            raise errors.TransportError("no zenoh endpoint given (e.g. tcp/127.0.0.1:7447)")
        for ep in endpoints:
            _check_endpoint(ep, tls=tls_ca is not None)
        if (tls_cert is None) != (tls_key is None):
            raise ValueError("tls_cert and tls_key go together")
        self._zenoh = zenoh
        self.endpoints = endpoints
        self.timeout = float(timeout)
        self._token = token
        settings = [
            ("mode", '"client"'),
            ("connect/endpoints", json.dumps(endpoints)),
            ("listen/endpoints", "[]"),
            ("scouting/multicast/enabled", "false"),
            ("adminspace/enabled", "false"),
        ]
        if tls_ca is not None:
            settings += [
                ("transport/link/tls/root_ca_certificate", json.dumps(str(tls_ca))),
                ("transport/link/tls/verify_name_on_connect", "true"),
            ]
        if tls_cert is not None:
            settings += [
                ("transport/link/tls/connect_certificate", json.dumps(str(tls_cert))),
                ("transport/link/tls/connect_private_key", json.dumps(str(tls_key))),
                ("transport/link/tls/enable_mtls", "true"),
            ]
        conf = zenoh.Config()
        for key, value in settings:
            conf.insert_json5(key, value)
        try:
            self._session = zenoh.open(conf)
        except Exception as e:  # zenoh.ZError
            raise errors.TransportError(f"cannot connect to zenoh at {endpoints}: {e}") from None
        self._encoding = zenoh.Encoding.APPLICATION_PROTOBUF
        # Sessions some server was seen holding (oldest forgotten first): for them, answers
        # only from servers that do not hold them mean the holder did not answer.
        self._known: "dict[str, None]" = {}

    def _remember(self, session_id: str) -> None:
        if session_id and session_id not in self._known:
            if len(self._known) >= KNOWN_SESSIONS:
                self._known.pop(next(iter(self._known)))
            self._known[session_id] = None

    def close(self) -> None:
        try:
            self._session.close()
        except Exception:  # already closed
            pass

    def _gather(self, op: str, session_id: str, request, response_type, target, enough, counted: bool = True) -> tuple[str, list, bool, bool]:
        """Sends one query and collects the decoded answers (a response or a StatusError /
        DecodeError) until the stream ends, or ``enough(answer)`` settles the call; returns the
        key, the answers, whether the query timed out and whether a reply was ignored because its
        MAC did not verify."""
        zenoh = self._zenoh
        if op in PER_SESSION_OPS:
            if not session_id or _BAD_SESSION_ID.search(session_id):
                why = "is empty" if not session_id else "contains one of / * $ ? #"
                raise errors.InvalidArgument(errors.INVALID_ARGUMENT, f"{op}: session_id '{session_id}' {why}", op)
        key = zenoh_key(op, session_id)
        if counted:
            self._count(op)
        payload = request.SerializeToString()
        extra = {}
        nonce = b""
        if self._token:
            attachment, nonce = auth.sign_request(self._token, key, payload)
            extra["attachment"] = attachment.encode()
        try:
            replies = self._session.get(
                key,
                payload=payload,
                encoding=self._encoding,
                target=target,
                consolidation=zenoh.ConsolidationMode.NONE,
                timeout=self.timeout + start_wait(op, request),
                **extra,
            )
        except Exception as e:
            raise errors.TransportError(f"cannot query {key}: {e}") from None
        answers: list = []
        refused = None
        timed_out = False
        unverified = False
        for reply in replies:
            ok = reply.ok
            if ok is not None:
                data = ok.payload.to_bytes()
                if self._token:
                    mac = auth.parse_reply_attachment(ok.attachment.to_bytes() if ok.attachment is not None else None)
                    if not auth.verify_reply(self._token, True, nonce, key, data, mac):
                        _log.debug("ignoring a zenoh reply on %s without a valid MAC", key)
                        unverified = True
                        continue
                try:
                    answer = response_type.FromString(data)
                except Exception as e:
                    answer = errors.DecodeError(f"reply from {key}: {e}")
            else:
                err = reply.err
                data = err.payload.to_bytes()
                if str(err.encoding) != str(self._encoding):
                    if data == b"Timeout":
                        timed_out = True
                        break
                    answer = errors.DecodeError(f"error reply from {key} is not a G-RL error ({err.encoding}): {data!r}")
                else:
                    if self._token:
                        split = auth.split_error_mac(data)
                        if split is None or not auth.verify_reply(self._token, False, nonce, key, split[0], split[1]):
                            _log.debug("ignoring a zenoh error reply on %s without a valid MAC", key)
                            unverified = True
                            try:
                                e = pb.Error.FromString(data)
                                if e.code == errors.UNAUTHENTICATED and refused is None:
                                    refused = errors.status_error(e.code, e.message + " (unsigned reply: the server could not authenticate this client's token)", op)
                            except Exception:
                                pass
                            continue
                        data = split[0]
                    try:
                        e = pb.Error.FromString(data)
                        answer = errors.from_proto(e, op)
                        if e.session_unknown and e.code == errors.NOT_FOUND:
                            answer = _NotHeld(answer, moved=e.session_moved)
                    except Exception as ex:
                        answer = errors.DecodeError(f"error reply from {key}: {ex}")
            answers.append(answer)
            if not isinstance(answer, _NotHeld) and enough(answer):
                break
        if not answers and refused is not None:
            answers.append(refused)
        return key, answers, timed_out, unverified

    def _choose(self, key: str, answers: list, known: bool = False):
        """The first answer that is not NOT_FOUND; else the first NOT_FOUND of a holder; else,
        when only servers that do not hold the session answered, a TransportError for a session
        seen held before (``known``: its holder did not answer, and may have acted) or their
        NOT_FOUND; else no reply."""
        not_found = None
        not_held = None
        for a in answers:
            if isinstance(a, _NotHeld):
                not_held = not_held or a.error
                continue
            if isinstance(a, errors.NotFound):
                not_found = not_found or a
                continue
            if isinstance(a, Exception):
                raise a
            return a
        if not_found is not None:
            raise not_found
        if not_held is not None:
            if known:
                raise _holder_gone(key, "the session", "call")
            raise not_held
        raise errors.TransportError(f"no reply from {key} within {self.timeout} s")

    def _successes(self, key: str, answers: list) -> list:
        ok = [a for a in answers if not isinstance(a, (Exception, _NotHeld))]
        return ok if ok else [self._choose(key, answers)]

    def _call(self, op, session_id, request, response_type):
        T = self._zenoh.QueryTarget
        if op == "create_session":
            key, answers, _, _ = self._gather(op, "", request, response_type, T.BEST_MATCHING, lambda a: False)
            created = self._successes(key, answers)
            for extra in created[1:]:
                try:
                    self.close_session(extra.session.session_id)
                except errors.GrlError:
                    pass
            self._remember(created[0].session.session_id)
            return created[0]
        if op == "list_sessions":
            key, answers, _, _ = self._gather(op, "", request, response_type, T.ALL, lambda a: False)
            seen, merged = set(), []
            for lst in self._successes(key, answers):
                for s in lst.sessions:
                    if s.session_id not in seen:
                        seen.add(s.session_id)
                        merged.append(s)
            return pb.ListSessionsResponse(sessions=merged)
        if op == "act_batch":
            key, answers, _, _ = self._gather(op, "", request, response_type, T.ALL, lambda a: False)
            batches = self._successes(key, answers)
            n, m = len(request.requests), len(request.returns)
            if any(len(b.results) != n or len(b.returns) != m for b in batches):
                raise errors.DecodeError(f"reply from {key}: a batch answer does not have {n} results and {m} return results")
            items = [(r.session_id, [b.results[i] for b in batches]) for i, r in enumerate(request.requests)]
            items += [(r.session_id, [b.returns[i] for b in batches]) for i, r in enumerate(request.returns)]
            for sid, answers_for_item in items:
                if all(_not_held_item(a) for a in answers_for_item):
                    if sid in self._known:
                        raise _holder_gone(key, f"session '{sid}'", "batch")
                else:
                    self._remember(sid)
            return pb.ActBatchResponse(
                results=_merge_items([b.results for b in batches]),
                returns=_merge_items([b.returns for b in batches]),
            )
        if op == "checkpoint":
            key, answers, _, _ = self._gather(op, "", request, response_type, T.ALL, lambda a: False)
            for a in answers:
                if isinstance(a, Exception) and not isinstance(a, errors.NotFound):
                    raise a
            done = self._successes(key, answers)
            return pb.CheckpointResponse(path="; ".join(c.path for c in done), sessions=sum(c.sessions for c in done))
        # Per-session calls: routed by zenoh to the session's owner alone (the complete queryable
        # it declares for the session), or to every server when none declares it. When the
        # server it was routed to no longer holds the session (session_moved: a fenced owner
        # still declared, a close through another transport), the only replies were not the
        # server's (a rogue queryable was routed to), or no holder answered a session this client
        # saw held (its declaration in flight), ask every server once more.
        settled = lambda a: not isinstance(a, errors.NotFound)  # noqa: E731
        per_session = op in PER_SESSION_OPS
        key, answers, timed_out, unverified = self._gather(op, session_id, request, response_type, T.BEST_MATCHING, settled)
        moved = any(isinstance(a, _NotHeld) and a.moved for a in answers)
        seen_held = per_session and session_id in self._known
        if per_session and not timed_out and all(isinstance(a, _NotHeld) for a in answers) and (moved or unverified or seen_held):
            _log.debug("no holder answered the owner-routed query on %s; asking every server", key)
            key, answers, _, _ = self._gather(op, session_id, request, response_type, T.ALL, settled, counted=False)
        known = per_session and session_id in self._known
        if per_session and any(not isinstance(a, _NotHeld) for a in answers):
            self._remember(session_id)
        result = self._choose(key, answers, known)
        if op == "close_session":
            self._known.pop(session_id, None)
        return result


def connect(url: str, timeout: float = DEFAULT_TIMEOUT, **security) -> Client:
    """A client from a URL: ``grpc://HOST:PORT`` or ``zenoh://tcp/HOST:PORT`` (several zenoh
    endpoints separated by commas); ``security`` are the clients' ``tls_ca``, ``tls_cert``,
    ``tls_key`` and ``token`` keywords."""
    if url.startswith("grpc://"):
        return GrpcClient(url[len("grpc://") :], timeout=timeout, **security)
    if url.startswith("zenoh://"):
        return ZenohClient(url[len("zenoh://") :].split(","), timeout=timeout, **security)
    raise ValueError(f"unknown server URL '{url}': expected grpc://HOST:PORT or zenoh://tcp/HOST:PORT")
