"""Schemathesis against the published OpenAPI spec: every check, on generated requests.

The API runs on a real uvicorn server in a background thread, with the parking service and
the gateway behind it on the in-memory bus; every operation is called as an operator (who
may call them all) with what Hypothesis generates from the spec, derandomized and with a
fixed number of examples per operation so that it runs the same way every time.
"""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import schemathesis
import uvicorn
from hypothesis import HealthCheck, settings

from tests.api.conftest import KEYS, SITE, occupancy, stack


class Server:
    def __init__(self, tmp: Path) -> None:
        self.tmp = tmp
        self.ready = threading.Event()
        self.url = ""
        self.headers: dict[str, str] = {}
        self.loop: asyncio.AbstractEventLoop | None = None
        self.stop: asyncio.Event | None = None
        self.error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        try:
            asyncio.run(self._main())
        except BaseException as exc:  # surfaced to the test
            self.error = exc
            self.ready.set()

    async def _main(self) -> None:
        self.loop = asyncio.get_running_loop()
        self.stop = asyncio.Event()
        async with stack(self.tmp) as s:
            for k, sensor in enumerate(SITE.sensors):
                await s.field.publish(
                    KEYS.occupancy_report(sensor.id),
                    occupancy(sensor.id, 1, k % 3 == 0, 1_765_533_600_000 + k),
                )
            config = uvicorn.Config(
                s.app, host="127.0.0.1", port=0, lifespan="off", log_config=None
            )
            server = uvicorn.Server(config)
            task = asyncio.create_task(server.serve())
            while not server.started:
                await asyncio.sleep(0.01)
            port = server.servers[0].sockets[0].getsockname()[1]
            self.url = f"http://127.0.0.1:{port}"
            self.headers = s.operator
            self.ready.set()
            await self.stop.wait()
            server.should_exit = True
            await task

    def __enter__(self) -> Server:
        self.thread.start()
        assert self.ready.wait(30)
        if self.error is not None:
            raise self.error
        return self

    def __exit__(self, *exc: Any) -> None:
        assert self.loop is not None and self.stop is not None
        self.loop.call_soon_threadsafe(self.stop.set)
        self.thread.join(10)


@pytest.fixture(scope="module")
def api_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Server]:
    with Server(tmp_path_factory.mktemp("schemathesis")) as server:
        yield server


@pytest.fixture(scope="module")
def api_schema(api_server: Server) -> Any:
    return schemathesis.openapi.from_url(f"{api_server.url}/openapi.json")


schema = schemathesis.pytest.from_fixture("api_schema")


@schema.parametrize()
@settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=list(HealthCheck),
    derandomize=True,
)
def test_the_api_keeps_its_contract(case: schemathesis.Case, api_server: Server) -> None:
    case.call_and_validate(base_url=api_server.url, headers=api_server.headers)
