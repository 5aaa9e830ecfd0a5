"""Vehicles that publish their state and take signed orders over real Zenoh, for the service tests.

    python -m tests.gs_fleet_peer --key HEX --fleet F --vehicles 1:10,10,2:20,80 \
        --listen tcp/127.0.0.1:P --connect tcp/127.0.0.1:Q --orders orders.jsonl

Each vehicle publishes a signed VehicleState at 5 Hz and answers order parts on its order key
with a signed OrderAck (or an error reply for a frame that does not authenticate), as the
rover daemon does; once an order is complete it is written to `--orders` as one JSON line
and the vehicle jumps to the order's last waypoint.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal

from comms import auth
from comms.auth import Signer, Verifier, parse_key
from comms.codec import Rejection
from comms.messages import Mode, OrderAck, OrderPart, VehicleState
from comms.transport import FleetKeys, Reply
from comms.zenoh_transport import ZenohSettings, ZenohTransport, endpoints


def keys_for(master: bytes, vehicle: int) -> tuple[bytes, bytes]:
    """(the key this vehicle signs with, the key orders are checked with): bench mode, both the
    shared secret every member's key is derived from."""
    secret = auth.fleet_key(master)
    return secret, secret


def state(vehicle: int, x: float, y: float, order_id: int) -> VehicleState:
    try:
        return VehicleState(vehicle, x, y, 0.0, Mode.GUIDED, True, order_id=order_id)
    except TypeError:  # a VehicleState with keyword-only yaw
        return VehicleState(vehicle, x, y, yaw_deg=0.0, mode=Mode.GUIDED, armed=True, order_id=order_id)


async def main(args: argparse.Namespace) -> None:
    master = parse_key(args.key)
    keys = FleetKeys(args.fleet)
    where: dict[int, list[float]] = {}
    for item in args.vehicles.split(","):
        if ":" in item:
            vid, x = item.split(":")
            where[int(vid)] = [float(x)]
        else:
            where[list(where)[-1]].append(float(item))
    transport = ZenohTransport(ZenohSettings(listen=endpoints(args.listen), connect=endpoints(args.connect)))
    stop = asyncio.Event()
    asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, stop.set)
    async with transport:
        signers = {v: Signer(keys_for(master, v)[0], v) for v in where}
        answer = {v: Signer(keys_for(master, v)[1], v) for v in where}
        verifiers = {v: Verifier(keys_for(master, v)[1]) for v in where}
        parts: dict[tuple[int, int], dict[int, OrderPart]] = {}
        current = {v: 0 for v in where}

        def handler_for(v: int):
            async def handle(key: str, payload: bytes) -> Reply:
                frame = verifiers[v].decode(payload)
                if isinstance(frame, Rejection):
                    return Reply(frame.reason.value.encode(), ok=False)
                part = frame.message
                if not isinstance(part, OrderPart) or part.vehicle_id != v:
                    return Reply(b"not an order part for this vehicle", ok=False)
                got = parts.setdefault((v, part.order_id), {})
                got[part.part] = part
                done = len(got) == part.parts
                if done:
                    waypoints = [w for k in sorted(got) for w in got[k].waypoints]
                    with open(args.orders, "a") as f:
                        f.write(json.dumps({"vehicle": v, "order_id": part.order_id, "sender": frame.sender,
                                            "waypoints": waypoints}) + "\n")
                    where[v] = list(waypoints[-1])
                    current[v] = part.order_id
                return Reply(answer[v].seal(OrderAck(part.order_id, v, len(got), part.parts, done)))
            return handle

        for v in where:
            transport.serve(keys.order(v), handler_for(v))
        while not stop.is_set():
            for v, (x, y) in where.items():
                await transport.publish(keys.state(v), signers[v].seal(state(v, x, y, current[v])))
            try:
                await asyncio.wait_for(stop.wait(), 0.2)
            except asyncio.TimeoutError:
                pass


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--key", required=True)
    parser.add_argument("--fleet", required=True)
    parser.add_argument("--vehicles", required=True, help="id:x,y,id:x,y...")
    parser.add_argument("--listen", default="")
    parser.add_argument("--connect", default="")
    parser.add_argument("--orders", required=True)
    asyncio.run(main(parser.parse_args()))
