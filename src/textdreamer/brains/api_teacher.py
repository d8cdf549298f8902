"""State labels from a teacher model behind an OpenAI-compatible chat-completions API (``--teacher api``).

:class:`ChatClient` speaks through the ``openai`` client (the optional extra ``api``:
``pip install 'textdreamer[api]'``), POSTing ``{base_url}/chat/completions``. The API key is read from
the environment variable named by ``api_key_env`` (default ``OPENAI_API_KEY``) and only ever put in the
Authorization header: never logged, cached or written; without it no Authorization header is sent (a
local server). Each request has a ``timeout`` (seconds; ``connect_timeout`` to open the connection);
408, 409, 429, 5xx, connection errors and timeouts are retried by the client, at most ``max_retries``
times, after the server's ``retry-after-ms`` / ``Retry-After`` or an exponential backoff (0.5 s
doubling, at most 8 s); other 4xx fail at once. Every failure is a one-line :class:`TeacherError`
naming the URL. Answers are cached on disk, one JSON file per sha256 of (model, messages), so a rerun
makes no request for what it has seen.

:class:`ApiStateTeacher` follows the paper's prompt structure (supplementary Sec. A): a system prompt
making the model a navigation state estimator; a user message with the instruction, the observation
text of the current view (the caption of the view the agent faces and a condensed panorama), and the
steps taken so far; it asks for the "done / now / next landmark" line. Requests run in a thread
pool of ``workers``.
"""

from __future__ import annotations

import hashlib
import json
import os
import threading
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path

from ..data.connectivity import nearest_view
from ..errors import ConfigError, TextdreamerError
from .directions import candidates, direction_word, move_heading

SYSTEM_PROMPT = (
    "You are a navigation state estimator for an agent that follows a natural-language instruction "
    "through a house. From the instruction, what the agent sees now and the steps it has taken, "
    "reason about which parts of the instruction are completed, which part the agent is executing "
    "now, and which landmark it should look for next."
)
ANSWER_FORMAT = "Reply with one line exactly in this format: done: <completed parts or 'nothing yet'>; now: <current part>; next landmark: <landmark>"


class TeacherError(TextdreamerError):
    """The teacher API failed for good (after retries, or a non-retryable status)."""


class ChatClient:
    """OpenAI-compatible chat completions through the ``openai`` client, with an on-disk answer cache.

    ``requests`` counts the HTTP requests sent (retries included), ``retries`` the retries among them,
    ``cache_hits`` the answers served from the cache."""

    def __init__(
        self,
        base_url: str,
        model: str,
        api_key_env: str = "OPENAI_API_KEY",
        cache_dir: str | Path | None = None,
        timeout: float = 60.0,
        connect_timeout: float = 10.0,
        max_retries: int = 5,
        temperature: float = 0.0,
        max_tokens: int = 96,
    ):
        try:
            import openai
        except ImportError:
            raise ConfigError("--teacher api needs the openai package: pip install 'textdreamer[api]'") from None
        self._openai = openai
        self.url = base_url.rstrip("/")
        self.model, self.api_key_env = model, api_key_env
        self.cache_dir = Path(cache_dir) if cache_dir else None
        self.timeout, self.connect_timeout, self.max_retries = timeout, connect_timeout, max_retries
        self.temperature, self.max_tokens = temperature, max_tokens
        self.requests = self.retries = self.cache_hits = 0
        self._lock = threading.Lock()
        self._last = threading.local()  # this thread's last call: retries taken (on_call_finished)
        key = os.environ.get(api_key_env)
        self._headers = None if key else {"Authorization": openai.Omit()}
        self._client = openai.OpenAI(
            base_url=self.url,
            api_key=key or "unused",  # no key: the Authorization header is omitted from each request
            timeout=openai.Timeout(timeout, connect=min(connect_timeout, timeout)),
            max_retries=max_retries,
            on_call_finished=self._call_finished,
        )

    def _call_finished(self, event) -> None:
        self._last.retries = event.retries_sent
        with self._lock:
            self.requests += event.attempts_sent
            self.retries += event.retries_sent

    def cache_key(self, messages: list[dict]) -> str:
        return hashlib.sha256(
            json.dumps({"model": self.model, "messages": messages}, sort_keys=True).encode()
        ).hexdigest()

    def _cache_file(self, key: str) -> Path | None:
        return self.cache_dir / key[:2] / f"{key}.json" if self.cache_dir else None

    def complete(self, messages: list[dict]) -> str:
        """The assistant's reply text to ``messages`` (from the cache when present)."""
        key = self.cache_key(messages)
        cf = self._cache_file(key)
        if cf is not None and cf.is_file():
            try:
                text = json.loads(cf.read_text())["content"]
                with self._lock:
                    self.cache_hits += 1
                return text
            except (json.JSONDecodeError, KeyError, TypeError):
                pass  # a damaged cache entry is fetched again
        text = self._post(messages)
        if cf is not None:
            cf.parent.mkdir(parents=True, exist_ok=True)
            tmp = cf.with_name(f"{cf.name}.{os.getpid()}.{threading.get_ident()}.tmp")
            tmp.write_text(json.dumps({"model": self.model, "content": text}))
            tmp.replace(cf)
        return text

    def _post(self, messages: list[dict]) -> str:
        oa = self._openai
        self._last.retries = 0
        try:
            reply = self._client.chat.completions.create(
                model=self.model,
                messages=messages,
                temperature=self.temperature,
                max_tokens=self.max_tokens,
                extra_headers=self._headers,
            )
        except oa.APIStatusError as e:
            raise TeacherError(self._failure(f"HTTP {e.status_code}{_reason(e)}")) from None
        except oa.APITimeoutError:
            raise TeacherError(self._failure(f"timed out ({self.timeout:g} s)")) from None
        except oa.APIConnectionError as e:
            raise TeacherError(self._failure(f"connection failed ({type(e.__cause__ or e).__name__})")) from None
        except oa.APIError as e:  # e.g. a 200 whose body is not JSON
            raise TeacherError(f"{self.url}/chat/completions: bad response ({type(e).__name__})") from None
        try:
            content = reply.choices[0].message.content
        except (AttributeError, IndexError, KeyError, TypeError):
            content = None
        if not isinstance(content, str):
            raise TeacherError(f"{self.url}/chat/completions: response without choices[0].message.content")
        return content.strip()

    def _failure(self, what: str) -> str:
        retries = getattr(self._last, "retries", 0)
        if retries:
            n = f"{retries} retr{'y' if retries == 1 else 'ies'}"
            return f"{self.url}/chat/completions: failed after {n} (last: {what})"
        return f"{self.url}/chat/completions: {what}"


def _reason(e) -> str:
    """' Reason phrase: the server's error message' of a status error, on one line, at most 200 characters."""
    phrase = getattr(getattr(e, "response", None), "reason_phrase", "") or ""
    body = getattr(e, "body", None)
    msg = body.get("message") if isinstance(body, dict) else None
    if isinstance(body, dict) and isinstance(body.get("error"), dict):
        msg = body["error"].get("message")
    text = f" {phrase}" if phrase else ""
    if isinstance(msg, str) and msg.strip():
        text += ": " + " ".join(msg.split())[:200]
    return text


def parse_state(reply: str) -> str:
    """The 'done: ...; now: ...; next landmark: ...' line of a reply (the whole reply flattened otherwise)."""
    for line in reply.splitlines():
        line = line.strip().strip("`").strip()
        if line.lower().startswith("done:") and "now:" in line.lower():
            return " ".join(line.split())
    return " ".join(reply.split())


class ApiStateTeacher:
    """State targets from a chat model, ``workers`` requests in flight."""

    name = "api"

    def __init__(self, client: ChatClient, condenser, root, workers: int = 4):
        self.client, self.condenser, self.root, self.workers = client, condenser, root, max(1, workers)

    def messages(self, item) -> list[dict]:
        ep, t = item.episode, item.step
        g = self.root.graph(ep.scan)
        facing = self.condenser.views.global_caption(ep.scan, item.viewpoint, nearest_view(item.heading, 0.0))
        moves = [w for w in (_move_word(g, ep.path, s, ep.heading) for s in range(1, t + 1)) if w]
        steps = f"{t} step{'s' if t != 1 else ''}" + (f" ({', '.join(moves)})" if moves else "")
        around = "; ".join(
            f"{w}: {self.condenser.describe(ep.scan, nb)}" for nb, w in candidates(g, item.viewpoint, item.heading)
        )
        user = (
            f"Instruction: {ep.instruction}\n"
            f"Current view: {facing}. Here: {self.condenser.describe(ep.scan, item.viewpoint)}.\n"
            f"Navigable directions: {around or 'none'}.\n"
            f"Steps taken: {steps}.\n{ANSWER_FORMAT}"
        )
        return [{"role": "system", "content": SYSTEM_PROMPT}, {"role": "user", "content": user}]

    def __call__(self, items: Iterable) -> Iterator[tuple[object, str]]:
        items = list(items)
        with ThreadPoolExecutor(max_workers=self.workers) as pool:
            futures = {pool.submit(self.client.complete, self.messages(it)): it for it in items}
            try:
                for fut in as_completed(futures):
                    yield futures[fut], parse_state(fut.result())
            finally:
                for fut in futures:
                    fut.cancel()


def _move_word(graph, path: list[str], step: int, start_heading: float) -> str | None:
    """Direction of the move into path[step] relative to the heading before it (None for no move)."""
    if path[step] == path[step - 1]:
        return None
    return direction_word(graph, path[step - 1], path[step], move_heading(graph, path, step - 1, start_heading))
