"""In-flight requests per stage: the server's slots, fewer while its answers slow down."""

import asyncio

from capa.perception.limit import AdaptiveLimit


def _run(limit: AdaptiveLimit, n: int, latency) -> list[int]:
    """`n` requests, each taking `latency(in_flight)` seconds; the limit seen at each start."""
    seen: list[int] = []

    async def one() -> None:
        async with limit.slot():
            seen.append(limit.in_flight)
            await asyncio.sleep(latency(limit.in_flight))

    async def main() -> None:
        await asyncio.gather(*(one() for _ in range(n)))

    asyncio.run(main())
    return seen


def test_a_queueing_server_gets_fewer_requests_in_flight():
    limit = AdaptiveLimit(8, "text", slow=1.5)
    # A queue: each waits for the others. The slope is large enough to stand out of a busy
    # machine's scheduling noise (4 ms a request in flight backed off on a quiet one only).
    seen = _run(limit, 60, lambda in_flight: 0.002 + 0.01 * in_flight)
    assert max(seen) <= 8
    assert limit.limit < 8  # it backed off


def test_a_server_that_keeps_up_keeps_its_slots():
    limit = AdaptiveLimit(4, "text")
    # 50 ms answers: a busy machine's scheduling delay (a few ms) stays far from the 2x that
    # counts as slow, where it could reach it against 5 ms.
    seen = _run(limit, 40, lambda in_flight: 0.05)
    assert limit.limit == 4 and max(seen) == 4


def test_the_limit_recovers_when_answers_are_fast_again():
    limit = AdaptiveLimit(4, "text", recover=4)
    limit.latencies.extend([0.01] * 5)
    limit._observe(0.1)  # one slow answer
    assert limit.limit == 3
    for _ in range(4):
        limit._observe(0.01)
    assert limit.limit == 4
    one = AdaptiveLimit(1, "vision")
    one.latencies.extend([0.01] * 5)
    one._observe(1.0)
    assert one.limit == 1  # never below one
