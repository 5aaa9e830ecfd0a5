"""The rover's planner thread: answers in order, errors raised at the caller, and a plan still
running never keeps the daemon's process from exiting."""

from __future__ import annotations

import asyncio
import subprocess
import sys

import pytest

from rover.recovery import PlannerThread


def test_answers_and_errors_come_back_to_their_callers_in_order():
    async def main():
        planner = PlannerThread()
        order: list[int] = []

        def job(k: int) -> int:
            order.append(k)
            if k == 2:
                raise ValueError("no path")
            return k * k

        results = await asyncio.gather(*(planner.run(job, k) for k in range(5)), return_exceptions=True)
        planner.close()
        return order, results

    order, results = asyncio.run(main())
    assert order == [0, 1, 2, 3, 4]
    assert results[:2] == [0, 1] and results[3:] == [9, 16]
    assert isinstance(results[2], ValueError)


def test_a_cancelled_call_is_not_run_and_the_next_one_is():
    async def main():
        planner = PlannerThread()
        ran: list[str] = []
        import threading

        gate = threading.Event()
        first = asyncio.ensure_future(planner.run(lambda: (gate.wait(30), ran.append("first"))))
        second = asyncio.ensure_future(planner.run(lambda: ran.append("second")))
        await asyncio.sleep(0)
        second.cancel()
        third = planner.run(lambda: ran.append("third") or "done")
        gate.set()
        await first
        answer = await third
        planner.close()
        return ran, answer

    ran, answer = asyncio.run(main())
    assert ran == ["first", "third"] and answer == "done"


@pytest.mark.parametrize("runner, exits", [("planner", True), pytest.param("to_thread", False, marks=pytest.mark.slow)])
def test_a_plan_still_running_does_not_keep_the_process_alive(runner, exits):
    """The loop's default executor joins its threads at exit; the planner thread does not. The
    wait starts once the script's main has returned (imports take long on a busy machine)."""
    code = f"""
import asyncio, time
from rover.recovery import PlannerThread

async def main():
    planner = PlannerThread()
    call = planner.run(time.sleep, 600) if {runner!r} == "planner" else asyncio.to_thread(time.sleep, 600)
    try:
        await asyncio.wait_for(call, 0.2)
    except asyncio.TimeoutError:
        pass
    planner.close()
    print("main done", flush=True)

asyncio.run(main())
"""
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "main done", proc.stderr.read()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            assert not exits, "the process was kept alive by a plan still running"
            return
        assert exits, "the default executor let the process exit: the comparison shows nothing"
        assert proc.returncode == 0, proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()
