"""State labels from a teacher model behind an OpenAI-compatible chat-completions API (``--teacher api``).

:class:`ChatClient` POSTs ``{base_url}/chat/completions`` with ``urllib.request``. The API key is read
from the environment variable named by ``api_key_env`` (default ``OPENAI_API_KEY``) and only ever put in
the Authorization header: never logged, cached or written. 429, 5xx, connection errors and timeouts
are retried with exponential backoff (``backoff * 2**attempt`` seconds, or the server's
``Retry-After``), at most ``max_retries`` times; other 4xx fail at once. Answers are cached on disk,
one JSON file per sha256 of (model, messages), so a rerun makes no request for what it has seen.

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
import random
import time
import urllib.error
import urllib.request
from collections.abc import Iterable, Iterator
from concurrent.futures import ThreadPoolExecutor, as_completed
from pathlib import Path
from threading import Lock

from ..data.connectivity import nearest_view
from ..errors import TextdreamerError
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
    """Minimal OpenAI-compatible chat-completions client with retries and an on-disk cache."""

    def __init__(
        self,
        base_url: str,
        model: str,
        api_key_env: str = "OPENAI_API_KEY",
        cache_dir: str | Path | None = None,
        timeout: float = 60.0,
        max_retries: int = 5,
        backoff: float = 1.0,
        max_backoff: float = 60.0,
        temperature: float = 0.0,
        max_tokens: int = 96,
    ):
        self.url = base_url.rstrip("/") + "/chat/completions"
        self.model, self.api_key_env = model, api_key_env
        self.cache_dir = Path(cache_dir) if cache_dir else None
        self.timeout, self.max_retries, self.backoff, self.max_backoff = timeout, max_retries, backoff, max_backoff
        self.temperature, self.max_tokens = temperature, max_tokens
        self.requests = self.retries = self.cache_hits = 0
        self._lock = Lock()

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
            except (json.JSONDecodeError, KeyError):
                pass  # a damaged cache entry is fetched again
        text = self._post(messages)
        if cf is not None:
            cf.parent.mkdir(parents=True, exist_ok=True)
            tmp = cf.with_name(f"{cf.name}.{os.getpid()}.tmp")
            tmp.write_text(json.dumps({"model": self.model, "content": text}))
            tmp.replace(cf)
        return text

    def _post(self, messages: list[dict]) -> str:
        body = json.dumps(
            {"model": self.model, "messages": messages, "temperature": self.temperature, "max_tokens": self.max_tokens}
        ).encode()
        headers = {"Content-Type": "application/json"}
        key = os.environ.get(self.api_key_env)
        if key:
            headers["Authorization"] = f"Bearer {key}"
        for attempt in range(self.max_retries + 1):
            req = urllib.request.Request(self.url, data=body, headers=headers, method="POST")
            with self._lock:
                self.requests += 1
            wait = None
            try:
                with urllib.request.urlopen(req, timeout=self.timeout) as resp:
                    payload = json.loads(resp.read().decode())
                try:
                    return str(payload["choices"][0]["message"]["content"]).strip()
                except (KeyError, IndexError, TypeError):
                    raise TeacherError(f"{self.url}: response without choices[0].message.content") from None
            except urllib.error.HTTPError as e:
                if e.code != 429 and e.code < 500:
                    raise TeacherError(f"{self.url}: HTTP {e.code} {e.reason}") from None
                wait = _retry_after(e.headers.get("Retry-After"))
                err = f"HTTP {e.code}"
            except (urllib.error.URLError, TimeoutError, ConnectionError) as e:
                err = type(e).__name__
            except json.JSONDecodeError:
                err = "malformed JSON"
            if attempt == self.max_retries:
                raise TeacherError(f"{self.url}: failed after {self.max_retries} retries (last: {err})")
            with self._lock:
                self.retries += 1
            if wait is None:
                wait = min(self.backoff * 2**attempt, self.max_backoff) * (1 + 0.1 * random.random())
            time.sleep(min(wait, self.max_backoff))
        raise AssertionError("unreachable")


def _retry_after(value: str | None) -> float | None:
    try:
        return max(float(value), 0.0) if value is not None else None
    except ValueError:
        return None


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
