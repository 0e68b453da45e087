"""An ExecutePush goal request that gets no answer is sent again as a new goal (clients.SuiteClient).

The failure emulated: rmw_fastrtps gives up sending a service response after 100 ms when the server
has not matched a new client's response reader yet, and rclpy's action server then drops the goal
without executing it. Here an in-process action server drops the first goal request it takes."""

from __future__ import annotations

import threading
from typing import Any

import pytest


def _server(context: Any, dropped: list[int], executed: list[str]) -> tuple[Any, Any, threading.Thread]:
    from pushpredict_interfaces.action import ExecutePush
    from rclpy.action import ActionServer
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node

    from pushpredict_ros import common as C

    class DroppingFirstGoal(ActionServer):  # type: ignore[misc]
        async def _execute_goal_request(self, request_header_and_message: Any) -> None:
            if not dropped:
                dropped.append(1)
                return  # no response, no execution: what the client sees when the response is lost
            await super()._execute_goal_request(request_header_and_message)

    def execute(handle: Any) -> Any:
        executed.append(bytes(handle.goal_id.uuid).hex())
        handle.succeed()
        return ExecutePush.Result(success=True, message="done", episode_index=7)

    node = Node("fake_arm_driver", context=context)
    DroppingFirstGoal(node, ExecutePush, C.EXECUTE_PUSH, execute_callback=execute)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    thread = threading.Thread(target=executor.spin, daemon=True)
    thread.start()
    return node, executor, thread


@pytest.mark.parametrize("attempts", [3, 1])
def test_unanswered_goal_is_sent_again(rclpy_context: Any, monkeypatch: pytest.MonkeyPatch, attempts: int) -> None:
    """With resends the push succeeds and exactly one goal executes; with one attempt (the control,
    the old behaviour) the same lost answer ends in 'no answer'."""
    from pushpredict_ros import clients

    monkeypatch.setattr(clients, "GOAL_WAIT_S", 1.5)
    monkeypatch.setattr(clients, "GOAL_ATTEMPTS", attempts)
    dropped: list[int] = []
    executed: list[str] = []
    node, executor, thread = _server(rclpy_context, dropped, executed)
    client = clients.SuiteClient(context=rclpy_context, name="resend_client")
    try:
        if attempts == 1:
            with pytest.raises(clients.CallError, match="no answer"):
                client.push((0.3, 0.0, 0.07), (0.4, 0.0, 0.07), 2.0, timeout=10.0)
            assert executed == []
        else:
            res = client.push((0.3, 0.0, 0.07), (0.4, 0.0, 0.07), 2.0, timeout=10.0)
            assert res.success and res.episode_index == 7
            assert len(executed) == 1
        assert dropped == [1]
    finally:
        client.close()
        executor.shutdown()
        node.destroy_node()
        thread.join(2.0)
