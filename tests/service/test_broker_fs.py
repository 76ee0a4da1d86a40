"""The embedded broker (service/broker_fs.py): kombu's filesystem transport with each message
written whole, so a consumer never reads a message that is still being written."""

from __future__ import annotations

import json
import time
from pathlib import Path

from kombu import Connection
from kombu.transport import resolve_transport

from service.broker_fs import Transport
from service.queue import JobQueue
from service.settings import Settings, broker_settings


def test_the_embedded_broker_writes_whole_messages_and_skips_part_files(tmp_path: Path) -> None:
    settings = Settings(data_dir=tmp_path, queue="sdp-test")
    url, options = broker_settings(settings)
    assert url == "filesystem://" and resolve_transport("filesystem") is Transport
    folder = Path(options["data_folder_in"])
    # a message another process is still writing: the consumer must leave it alone
    part = folder / "~1_abc.sdp-test.msg.part"
    part.write_bytes(b"")
    JobQueue(settings).send("learn", "job-1")
    JobQueue(settings).send("evaluate", "job-2")
    msgs = sorted(folder.glob("*.sdp-test.msg"))
    assert len(msgs) == 2 and not list(folder.glob("~*.part"))[1:]  # only the planted part file
    assert all(json.loads(m.read_bytes())["headers"]["id"] in ("job-1", "job-2") for m in msgs)
    with Connection(url, transport_options=options) as conn:
        q = conn.SimpleQueue("sdp-test")
        got = []
        for _ in range(2):
            m = q.get(timeout=2)
            got.append(m.headers["id"])
            m.ack()
        q.close()
    assert got == ["job-1", "job-2"]
    assert part.exists() and not list(folder.glob("*.sdp-test.msg"))


def test_a_consumer_polling_while_a_producer_writes_gets_every_message_whole(tmp_path: Path) -> None:
    """A producer thread puts 500 messages while the consumer drains the queue as fast as it can:
    every message arrives once, and whole. (The window in which kombu's own transport lets a
    consumer read a message still being written is narrow: this test passed 5 of 5 runs with kombu's
    transport too, so it guards delivery under concurrency rather than reproducing that race.)"""
    import threading

    url, options = broker_settings(Settings(data_dir=tmp_path))
    n, errors = 500, []

    def produce() -> None:
        try:
            with Connection(url, transport_options=options) as conn:
                q = conn.SimpleQueue("stress")
                for i in range(n):
                    q.put({"i": i})
                q.close()
        except Exception as e:  # noqa: BLE001 - reported below
            errors.append(e)

    got: list[int] = []
    with Connection(url, transport_options=options) as conn:
        # the consumer binds the queue first, as a worker does at start: kombu creates an exchange's
        # table file as it does a message (empty, then written), which service/broker_fs.py leaves
        # as it is; once the table exists, later bindings update it under a lock
        q = conn.SimpleQueue("stress")
        producer = threading.Thread(target=produce)
        producer.start()
        deadline = time.monotonic() + 60
        while len(got) < n and time.monotonic() < deadline and not errors:
            try:
                m = q.get(timeout=0.2)
            except q.Empty:
                continue
            got.append(m.payload["i"])
            m.ack()
        q.close()
    producer.join()
    assert not errors and sorted(got) == list(range(n))  # order within a millisecond is by uuid, as in kombu
