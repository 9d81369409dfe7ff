"""The slowest requests `mhch serve` accepts or refuses, on loopback: for the "limits and
failure behaviour" table of docs/serving.md.

    python benchmarks/worst_request.py --run RUN [--json]

Starts the server as a separate process with its default limits on a free 127.0.0.1 port
(like load_server.py), then times: pathological raw text (random CJK ideographs, which
jieba.posseg tags character by character) streamed and in /score, the longest such text that
is still accepted, a /score of the most utterances allowed, an oversized chunked body, and
unparseable bodies. While each slow request runs, /health is polled and its slowest answer
is reported. Only raw-text runs exercise the text paths.
"""

from __future__ import annotations

import argparse
import json
import random
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
from load_server import fixture_utterances, free_port, start_server, wait_until_up


def random_cjk(n: int, seed: int = 0) -> str:
    rng = random.Random(seed)
    return "".join(chr(rng.randint(0x4E00, 0x9FA5)) for _ in range(n))


def timed(client: httpx.Client, call: Callable[[], httpx.Response]) -> dict[str, Any]:
    """One request, with /health polled every 50 ms from another connection meanwhile."""
    done = threading.Event()
    health: list[float] = []

    def poll() -> None:
        with httpx.Client(base_url=str(client.base_url), timeout=120) as other:
            while not done.is_set():
                start = time.perf_counter()
                other.get("/health")
                health.append(time.perf_counter() - start)
                done.wait(0.05)

    poller = threading.Thread(target=poll)
    poller.start()
    start = time.perf_counter()
    response = call()
    seconds = time.perf_counter() - start
    done.set()
    poller.join()
    detail = response.json().get("detail") if response.status_code != 200 else None
    return {
        "status": response.status_code,
        "seconds": round(seconds, 3),
        "health_max_ms": round(max(health, default=0.0) * 1000, 1),
        "detail": detail[:160] if isinstance(detail, str) else None,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--run", type=Path, required=True, help="a raw-text causal run directory")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--quick", action="store_true", help="skip the search for the longest accepted text")
    args = parser.parse_args()

    port = free_port()
    url = f"http://127.0.0.1:{port}"
    server = start_server(args.run, port, max_conversations=10000)
    report: dict[str, Any] = {}
    try:
        info = wait_until_up(url, server)
        limits = info["limits"]
        report["limits"] = limits
        texts = [text for _, text in fixture_utterances()]
        with httpx.Client(base_url=url, timeout=300) as client:

            def post(cid: str, text: str) -> httpx.Response:
                return client.post(
                    f"/conversations/{cid}/utterances", json={"role": "customer", "text": text}
                )

            report["normal_utterance"] = timed(client, lambda: post("normal", texts[0]))
            chars = limits.get("max_text_chars", 2000)
            report[f"stream_{chars}_random_cjk"] = timed(client, lambda: post("cjk", random_cjk(chars)))
            score_body = {"utterances": [{"role": "customer", "text": random_cjk(1000, s)} for s in range(5)]}
            report["score_5x1000_random_cjk"] = timed(client, lambda: client.post("/score", json=score_body))
            # The longest random-CJK utterance still accepted, in steps of 50 characters.
            accepted: dict[str, Any] | None = None
            for n in () if args.quick else range(50, chars + 1, 50):
                result = timed(client, lambda n=n: post(f"len-{n}", random_cjk(n, n)))
                if result["status"] != 200:
                    break
                accepted = {"chars": n, **result}
            report["longest_accepted_random_cjk"] = accepted
            most = min(limits.get("max_score_utterances", 500), int(info.get("max_utterances") or 500))
            many = {"utterances": [{"role": "customer", "text": texts[i % len(texts)]} for i in range(most)]}
            report[f"score_{most}_fixture_utterances"] = timed(
                client, lambda: client.post("/score", json=many)
            )

            def chunked() -> Iterator[bytes]:
                yield b'{"role": "customer", "text": "hi"}'
                for _ in range(20_000):  # 20 MB of padding, no Content-Length
                    yield b" " * 1000

            headers = {"content-type": "application/json"}
            report["chunked_20MB_body"] = timed(
                client, lambda: client.post("/conversations/c/utterances", content=chunked(), headers=headers)
            )
            for name, body in (
                ("invalid_utf8", b'{"role": "customer", "text": "\xff"}'),
                ("nested_100k", b"[" * 100_000 + b"]" * 100_000),
            ):
                report[name] = timed(
                    client, lambda body=body: client.post("/score", content=body, headers=headers)
                )
    finally:
        server.terminate()
        server.wait(timeout=10)
    print(json.dumps(report, indent=None if args.json else 2, ensure_ascii=False))


if __name__ == "__main__":
    main()
