"""The API teacher's chat client against a local HTTP server (127.0.0.1): retries, Retry-After, cache, key."""

from __future__ import annotations

import json
import threading
from http.server import BaseHTTPRequestHandler, HTTPServer

import pytest

from textdreamer.brains.api_teacher import ChatClient, TeacherError, parse_state
from textdreamer.brains.labels import collect_labels, labels_path, read_labels
from textdreamer.data.root import DatasetRoot

REPLY = "done: nothing yet; now: walk past the sofa; next landmark: stairs"


class _Server:
    """A scripted chat-completions server: ``script`` is a list of statuses, then 200 forever."""

    def __init__(self, script=()):
        self.script, self.requests, self.auth = list(script), [], []
        outer = self

        class Handler(BaseHTTPRequestHandler):
            def do_POST(self):
                body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
                outer.requests.append(body)
                outer.auth.append(self.headers.get("Authorization"))
                status = outer.script.pop(0) if outer.script else 200
                if status != 200:
                    self.send_response(status)
                    if status == 429:
                        self.send_header("Retry-After", "0")
                    self.end_headers()
                    self.wfile.write(b'{"error": "busy"}')
                    return
                user = body["messages"][-1]["content"]
                text = REPLY if "Instruction:" in user else f"echo {user}"
                data = json.dumps({"choices": [{"message": {"role": "assistant", "content": text}}]}).encode()
                self.send_response(200)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                self.end_headers()
                self.wfile.write(data)

            def log_message(self, *a):
                pass

        self.httpd = HTTPServer(("127.0.0.1", 0), Handler)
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
        c = ChatClient(srv.url, "m", api_key_env="TEST_TEACHER_KEY", cache_dir=tmp_path / "cache", backoff=0.01)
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
        c = ChatClient(srv.url, "m", cache_dir=None, max_retries=2, backoff=0.01)
        with pytest.raises(TeacherError, match="after 2 retries") as e:
            c.complete(MSG)
        assert len(srv.requests) == 3 and "Bearer" not in str(e.value)
    with _Server([401]) as srv:
        c = ChatClient(srv.url, "m", backoff=0.01)
        with pytest.raises(TeacherError, match="HTTP 401"):
            c.complete(MSG)
        assert len(srv.requests) == 1


def test_parse_state():
    assert parse_state(f"Sure.\n{REPLY}\n") == REPLY
    assert parse_state("`done: a; now: b; next landmark: c`") == "done: a; now: b; next landmark: c"
    assert parse_state("no format\nat all") == "no format at all"


def test_api_teacher_labels_concurrent_and_cached(tiny_root, tmp_path):
    root = DatasetRoot(tiny_root)
    api = {"base_url": None, "model": "teacher", "cache_dir": str(tmp_path / "cache"), "workers": 3, "backoff": 0.01}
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
