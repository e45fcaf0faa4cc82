"""The uvicorn HTTP protocol with the API's error shape for requests it cannot parse.

A malformed request line, header or ``Content-Length`` never reaches the app: uvicorn's parser
refuses it and answers a plain-text 400. These subclasses answer the same 400 with the
``{"error": {...}}`` body every other error has (then close, as uvicorn does)."""

from __future__ import annotations

import json

BAD_REQUEST_BODY = json.dumps({"error": {
    "code": "bad_request",
    "message": "malformed HTTP request (request line, a header, or Content-Length)",
    "details": None,
}}).encode()


def _httptools_protocol():
    from uvicorn.protocols.http.httptools_impl import STATUS_LINE, HttpToolsProtocol

    class JsonErrorHttpToolsProtocol(HttpToolsProtocol):
        def send_400_response(self, msg: str) -> None:
            content = [STATUS_LINE[400]]
            for name, value in self.server_state.default_headers:
                content.extend([name, b": ", value, b"\r\n"])
            content.extend([b"content-type: application/json\r\n",
                            b"content-length: " + str(len(BAD_REQUEST_BODY)).encode("ascii") + b"\r\n",
                            b"x-content-type-options: nosniff\r\n", b"connection: close\r\n", b"\r\n",
                            BAD_REQUEST_BODY])
            self.transport.write(b"".join(content))
            self.transport.close()

    return JsonErrorHttpToolsProtocol


def _h11_protocol():
    import h11
    from uvicorn.protocols.http.h11_impl import STATUS_PHRASES, H11Protocol

    class JsonErrorH11Protocol(H11Protocol):
        def send_400_response(self, msg: str) -> None:
            headers = [(b"content-type", b"application/json"), (b"x-content-type-options", b"nosniff"),
                       (b"connection", b"close")]
            for data in (self.conn.send(h11.Response(status_code=400, headers=headers, reason=STATUS_PHRASES[400])),
                         self.conn.send(h11.Data(data=BAD_REQUEST_BODY)), self.conn.send(h11.EndOfMessage())):
                self.transport.write(data)
            self.transport.close()

    return JsonErrorH11Protocol


def http_protocol():
    """The protocol class for ``uvicorn.Config(http=...)``: httptools where installed (uvicorn's
    own choice), else h11."""
    try:
        import httptools  # noqa: F401
    except ImportError:
        return _h11_protocol()
    return _httptools_protocol()
