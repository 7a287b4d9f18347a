"""A gRPC proxy in front of a real env server that injects one fault into the Nth Step call:
`before_send` (the server never sees it), `in_flight` (the server steps, the reply is lost),
`after_reply` (the reply arrives, then the next call fails), or `dead` (from the Nth Step on,
every call fails: the server is gone for good). A `StepStream` is served message by message: each
request is one Step call upstream (counted and faulted like a unary Step), and a fault ends the
stream with its status, as a real server's failed stream request does."""

from __future__ import annotations

import threading
from concurrent import futures

import grpc

MAX = 256 * 1024 * 1024
OPTIONS = [("grpc.max_send_message_length", MAX), ("grpc.max_receive_message_length", MAX)]
MODES = ("before_send", "in_flight", "after_reply", "dead")


class FaultProxy(grpc.GenericRpcHandler):
    def __init__(self, upstream: str, mode: str, at_step: int) -> None:
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}")
        self.mode, self.at_step = mode, at_step
        self.steps = 0
        self.injected = 0
        self.fail_next = False
        self.lock = threading.Lock()
        self.upstream = grpc.insecure_channel(upstream, options=OPTIONS)
        self.server = grpc.server(futures.ThreadPoolExecutor(max_workers=8), options=OPTIONS)
        self.server.add_generic_rpc_handlers((self,))
        self.port = self.server.add_insecure_port("127.0.0.1:0")
        self.addr = f"127.0.0.1:{self.port}"
        self.server.start()

    def stop(self) -> None:
        self.server.stop(0)
        self.upstream.close()

    def service(self, details: grpc.HandlerCallDetails) -> grpc.RpcMethodHandler | None:
        method = details.method
        if method.endswith("/StepStream"):
            step = method[: -len("StepStream")] + "Step"
            return grpc.stream_stream_rpc_method_handler(
                lambda requests, ctx: (self.forward(step, req, ctx) for req in requests))
        return grpc.unary_unary_rpc_method_handler(lambda req, ctx: self.forward(method, req, ctx))

    def forward(self, method: str, req: bytes, ctx: grpc.ServicerContext) -> bytes:
        call = self.upstream.unary_unary(method)
        inject, arm_after = None, False
        with self.lock:
            if self.mode == "dead" and self.steps >= self.at_step:
                inject = "dead"
            elif self.fail_next:
                self.fail_next, inject = False, "after_reply"
            elif method.endswith("/Step"):
                self.steps += 1
                if self.steps == self.at_step:
                    arm_after = self.mode == "after_reply"
                    inject = None if arm_after else self.mode
            if inject:
                self.injected += 1
        if inject in ("before_send", "dead", "after_reply"):
            ctx.abort(grpc.StatusCode.UNAVAILABLE, f"injected fault: {inject}")
        if inject == "in_flight":
            call(req, timeout=60)
            ctx.abort(grpc.StatusCode.UNAVAILABLE, "injected fault: reply lost in flight")
        reply = call(req, timeout=60)
        if arm_after:
            with self.lock:
                self.fail_next = True
        return reply
