"""The API teacher's chat client (the openai client) against a local HTTP server on 127.0.0.1: retries,
Retry-After, timeouts, bad responses as one-line errors, cache, key."""

from __future__ import annotations

import json
import socket
import sys
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import pytest

from textdreamer.brains.api_teacher import ChatClient, TeacherError, parse_state
from textdreamer.brains.labels import collect_labels, labels_path, read_labels
from textdreamer.data.root import DatasetRoot
from textdreamer.errors import ConfigError

REPLY = "done: nothing yet; now: walk past the sofa; next landmark: stairs"


class _Server:
    """A scripted chat-completions server: ``script`` lists what the next requests get (an HTTP status,
    "slow": a reply after 0.5 s, "text": a 200 that is not JSON, "nochoices": JSON without choices), then
    200 forever. Retryable statuses ask for a 10 ms wait (``retry-after-ms``; ``Retry-After`` for 429)."""

    def __init__(self, script=()):
        self.script, self.requests, self.auth = list(script), [], []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def _send(self, status, data, ctype="application/json", headers=()):
                self.send_response(status)
                self.send_header("Content-Type", ctype)
                self.send_header("Content-Length", str(len(data)))
                for k, v in headers:
                    self.send_header(k, v)
                self.end_headers()
                self.wfile.write(data)

            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                outer.requests.append(body)
                outer.auth.append(self.headers.get("Authorization"))
                what = outer.script.pop(0) if outer.script else 200
                if what == "slow":
                    time.sleep(0.5)  # past the client's timeout: the client has gone
                    return
                if what == "text":
                    return self._send(200, b"<html>not json</html>", "text/html")
                if what == "nochoices":
                    return self._send(200, b'{"id": "x", "object": "chat.completion"}')
                if what != 200:
                    wait = [("Retry-After", "0.01")] if what == 429 else [("retry-after-ms", "10")]
                    err = json.dumps({"error": {"message": f"scripted {what}\nsecond line", "type": "x"}})
                    return self._send(what, err.encode(), headers=wait if what == 429 or what >= 500 else ())
                user = body["messages"][-1]["content"]
                text = REPLY if "Instruction:" in user else f"echo {user}"
                data = json.dumps({"choices": [{"index": 0, "message": {"role": "assistant", "content": text}}]})
                self._send(200, data.encode())

            def log_message(self, *a):
                pass

        self.httpd = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.httpd.daemon_threads = True
        self.url = f"http://127.0.0.1:{self.httpd.server_address[1]}/v1"
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)

    def __enter__(self):
        self.thread.start()
        return self

    def __exit__(self, *exc):
        self.httpd.shutdown()
        self.httpd.server_close()


MSG = [{"role": "system", "content": "s"}, {"role": "user", "content": "hello"}]


def test_retries_500_and_429_then_succeeds(tmp_path, monkeypatch):
    monkeypatch.setenv("TEST_TEACHER_KEY", "sk-secret-123")
    with _Server([500, 429]) as srv:
        c = ChatClient(srv.url, "m", api_key_env="TEST_TEACHER_KEY", cache_dir=tmp_path / "cache")
        assert c.complete(MSG) == "echo hello"
        assert len(srv.requests) == 3 and c.retries == 2 and c.requests == 3
        assert srv.requests[-1]["model"] == "m" and srv.requests[-1]["messages"] == MSG
        assert srv.auth[-1] == "Bearer sk-secret-123"
        # Cache hit: no request.
        assert c.complete(MSG) == "echo hello"
        assert len(srv.requests) == 3 and c.cache_hits == 1
        # A second client on the same cache makes no request either.
        c2 = ChatClient(srv.url, "m", api_key_env="TEST_TEACHER_KEY", cache_dir=tmp_path / "cache")
        assert c2.complete(MSG) == "echo hello" and len(srv.requests) == 3
        # Another model is another cache key.
        ChatClient(srv.url, "m2", api_key_env="TEST_TEACHER_KEY", cache_dir=tmp_path / "cache").complete(MSG)
        assert len(srv.requests) == 4
    stored = "".join(p.read_text() for p in (tmp_path / "cache").rglob("*.json"))
    assert "sk-secret-123" not in stored


def test_gives_up_and_does_not_retry_4xx(tmp_path):
    with _Server([503, 503, 503]) as srv:
        c = ChatClient(srv.url, "m", cache_dir=None, max_retries=2)
        with pytest.raises(TeacherError) as e:
            c.complete(MSG)
        assert str(e.value) == (
            f"{srv.url}/chat/completions: failed after 2 retries "
            "(last: HTTP 503 Service Unavailable: scripted 503 second line)"
        )
        assert len(srv.requests) == 3 and c.requests == 3 and c.retries == 2
    with _Server([401]) as srv:
        c = ChatClient(srv.url, "m")
        with pytest.raises(TeacherError) as e:
            c.complete(MSG)
        assert str(e.value) == f"{srv.url}/chat/completions: HTTP 401 Unauthorized: scripted 401 second line"
        assert len(srv.requests) == 1 and c.retries == 0
        assert srv.auth == [None]  # no key in the environment: no Authorization header


def test_timeouts_connection_errors_and_bad_bodies_are_one_line_errors(monkeypatch):
    monkeypatch.delenv("OPENAI_API_KEY", raising=False)
    with _Server(["slow", "slow"]) as srv:
        c = ChatClient(srv.url, "m", timeout=0.1, max_retries=1)
        with pytest.raises(TeacherError) as e:
            c.complete(MSG)
        assert str(e.value) == f"{srv.url}/chat/completions: failed after 1 retry (last: timed out (0.1 s))"
        assert len(srv.requests) == 2
        c = ChatClient(srv.url, "m", timeout=0.1, max_retries=1)
        assert c.complete(MSG) == "echo hello"  # the server answers in time again
    with socket.socket() as s:  # a port with nothing listening
        s.bind(("127.0.0.1", 0))
        url = f"http://127.0.0.1:{s.getsockname()[1]}/v1"
    c = ChatClient(url, "m", max_retries=1)
    with pytest.raises(TeacherError) as e:
        c.complete(MSG)
    assert str(e.value).startswith(f"{url}/chat/completions: failed after 1 retry (last: connection failed (")
    with _Server(["text", "nochoices"]) as srv:
        c = ChatClient(srv.url, "m")
        for _ in range(2):
            with pytest.raises(TeacherError) as e:
                c.complete(MSG)
            assert "\n" not in str(e.value) and str(e.value).startswith(f"{srv.url}/chat/completions: ")
            assert "choices[0].message.content" in str(e.value) or "bad response" in str(e.value)
        assert len(srv.requests) == 2  # a 200 is not retried


def test_without_openai_a_config_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "openai", None)  # import openai raises ImportError
    with pytest.raises(ConfigError, match=r"pip install 'textdreamer\[api\]'"):
        ChatClient("http://127.0.0.1:9/v1", "m")


def test_parse_state():
    assert parse_state(f"Sure.\n{REPLY}\n") == REPLY
    assert parse_state("`done: a; now: b; next landmark: c`") == "done: a; now: b; next landmark: c"
    assert parse_state("no format\nat all") == "no format at all"


def test_api_teacher_labels_concurrent_and_cached(tiny_root, tmp_path):
    root = DatasetRoot(tiny_root)
    api = {"base_url": None, "model": "teacher", "cache_dir": str(tmp_path / "cache"), "workers": 3}
    with _Server([500]) as srv:
        api["base_url"] = srv.url
        s = collect_labels(root, "R2R", "state", ["train"], teacher="api", api_options=api)
        n = sum(len(e.path) for e in root.episodes("R2R", "train"))
        assert s["train"]["written"] == n and len(srv.requests) == n + 1  # one 500 retried
        user = srv.requests[-1]["messages"][1]["content"]
        assert srv.requests[-1]["messages"][0]["content"].startswith("You are a navigation state estimator")
        assert "Instruction:" in user and "Current view:" in user and "Steps taken:" in user
        recs = read_labels(labels_path(root, "state", "train"))
        assert {r["target"] for r in recs} == {REPLY} and {r["teacher"] for r in recs} == {"api"}
        labels_path(root, "state", "train").unlink()
        collect_labels(root, "R2R", "state", ["train"], teacher="api", api_options=api)
        assert len(srv.requests) == n + 1  # every answer came from the cache


def test_cli_reports_a_teacher_failure_in_one_line(tiny_root, tmp_path, capsys, monkeypatch):
    from textdreamer.cli import main

    monkeypatch.setenv("TEST_TEACHER_KEY", "sk-secret-456")
    with _Server([401]) as srv:
        args = ["labels", "collect", "--root", str(tiny_root), "--dataset", "R2R", "--brain", "state"]
        args += ["--teacher", "api", "--split", "train", "--api-base-url", srv.url, "--api-workers", "1"]
        args += ["--api-key-env", "TEST_TEACHER_KEY", "--api-cache", str(tmp_path / "cache")]
        assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1] == f"textdreamer: error: {srv.url}/chat/completions: HTTP 401 Unauthorized: scripted 401 second line"
    assert "Traceback" not in "\n".join(err) and "sk-secret-456" not in "\n".join(err)
    assert srv.auth[0] == "Bearer sk-secret-456"
