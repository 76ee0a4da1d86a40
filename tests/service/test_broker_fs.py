"""The embedded broker (service/broker_fs.py): kombu's filesystem transport with each message
written whole, so a consumer never reads a message that is still being written."""

from __future__ import annotations

import json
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
