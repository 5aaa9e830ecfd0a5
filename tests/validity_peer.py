"""A vehicle that runs only the validity protocol, over real Zenoh, for the service tests.

    python -m tests.validity_peer --id 2 --vehicles 1,2,3 --units 10,11 --key HEX \
        --listen tcp/127.0.0.1:P2 --connect tcp/127.0.0.1:P1,tcp/127.0.0.1:P3 --views views.json

`views.json` maps vehicle ids to [[seen vehicles], [seen units]]; the peer reads it again
whenever it changes, as a rover's perception would change.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal

from comms.auth import Signer, Verifier, parse_key
from comms.protocol import ProtocolParams, Roster, ValidityNode
from comms.transport import FleetKeys
from comms.validity import ValidityService
from comms.zenoh_transport import ZenohSettings, ZenohTransport, endpoints


def ids(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.split(",") if v)


async def main(args: argparse.Namespace) -> None:
    key = parse_key(args.key)
    roster = Roster(ids(args.vehicles), ids(args.units))
    node = ValidityNode(args.id, roster, ProtocolParams(budget_ms=1500, retry_ms=150))
    transport = ZenohTransport(ZenohSettings(listen=endpoints(args.listen), connect=endpoints(args.connect)))
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    async with transport:
        service = ValidityService(node, transport, FleetKeys(args.fleet), Signer(key, args.id), Verifier(key),
                                  period_s=args.period, min_gap_s=0.2)
        task = asyncio.create_task(service.run())
        stamp = None
        while not stop.is_set():
            try:
                mtime = os.stat(args.views).st_mtime_ns
                if mtime != stamp:
                    stamp = mtime
                    with open(args.views) as f:
                        seen_v, seen_u = json.load(f).get(str(args.id), [[], []])
                    service.observe(seen_v, seen_u)
            except (OSError, ValueError):
                pass  # the test is rewriting the file: read it next time
            try:
                await asyncio.wait_for(stop.wait(), 0.05)
            except asyncio.TimeoutError:
                pass
        task.cancel()


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--id", type=int, required=True)
    parser.add_argument("--vehicles", required=True)
    parser.add_argument("--units", default="")
    parser.add_argument("--key", required=True)
    parser.add_argument("--fleet", default="validity")
    parser.add_argument("--listen", default="")
    parser.add_argument("--connect", default="")
    parser.add_argument("--views", required=True)
    parser.add_argument("--period", type=float, default=1.0)
    asyncio.run(main(parser.parse_args()))
