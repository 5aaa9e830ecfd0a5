"""Publishes validity reports, good and bad, over real Zenoh, for the fleet status tests.

    python -m tests.report_publisher --fleet F --listen tcp/127.0.0.1:P --spec spec.json

`spec.json` is a list of frames to publish every `--period` seconds, each on
`FleetKeys.validity_report(on)`; a frame is sealed afresh each time (so that honest ones
are no replays):
    {"on": 6, "sender": 6, "key": HEX, "report": {ValidityReport fields, "missing" as hex}}
    {"on": 8, "sender": 8, "key": HEX, "state": true}      a VehicleState on a report key
    {"on": 7, "raw": HEX}                                   bytes as they are
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal

from comms.auth import Signer, parse_key
from comms.messages import ValidityReport, VehicleState
from comms.transport import FleetKeys
from comms.zenoh_transport import ZenohSettings, ZenohTransport, endpoints


def frames(spec: list[dict], signers: dict[int, Signer]) -> list[tuple[int, bytes]]:
    out = []
    for k, item in enumerate(spec):
        if "raw" in item:
            out.append((item["on"], bytes.fromhex(item["raw"])))
            continue
        signer = signers.setdefault(k, Signer(parse_key(item["key"]), item["sender"]))
        if item.get("state"):
            message = VehicleState(item["sender"], 1.0, 2.0, 0.0)
        else:
            message = ValidityReport(**{**item["report"], "missing": bytes.fromhex(item["report"]["missing"])})
        out.append((item["on"], signer.seal(message)))
    return out


async def main(args: argparse.Namespace) -> None:
    with open(args.spec) as f:
        spec = json.load(f)
    keys = FleetKeys(args.fleet)
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    signers: dict[int, Signer] = {}
    async with ZenohTransport(ZenohSettings(listen=endpoints(args.listen))) as transport:
        while not stop.is_set():
            for on, frame in frames(spec, signers):
                await transport.publish(keys.validity_report(on), frame)
            try:
                await asyncio.wait_for(stop.wait(), args.period)
            except asyncio.TimeoutError:
                pass


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--fleet", required=True)
    parser.add_argument("--listen", required=True)
    parser.add_argument("--spec", required=True)
    parser.add_argument("--period", type=float, default=0.25)
    asyncio.run(main(parser.parse_args()))
