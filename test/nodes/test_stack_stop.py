"""Stack.stop retrieves the exceptions of callbacks that ended after the executor's last spin_once.

rclpy's MultiThreadedExecutor raises a callback's exception at its next spin_once; one that ends after the last
(the stack is stopping) would otherwise be printed by rclpy as an anonymous "The following exception was never
retrieved" when its task is collected (seen at the end of bench_tracking's runs). Stack.stop logs it instead,
naming the exception and where it was raised.
"""

import gc
import types

from rclpy.task import Future

from hi2gsloc_ros.nodes.stack import Stack


def _raise_in_a_callback():
    raise RuntimeError("cannot use Destroyable because destruction was requested")


def test_unretrieved_callback_errors_are_logged_with_where_they_were_raised(capfd):
    # earlier tests' executors may leave unretrieved futures of their own: collect and discard their output first
    gc.collect()
    capfd.readouterr()
    failed, fine, pending = Future(), Future(), Future()
    try:
        _raise_in_a_callback()
    except RuntimeError as e:
        failed.set_exception(e)
    fine.set_result(None)
    stack = types.SimpleNamespace(executor=types.SimpleNamespace(_futures=[failed, fine, pending]))
    Stack._report_unretrieved_callback_errors(stack)  # type: ignore[arg-type]
    del failed, fine, pending, stack
    gc.collect()
    err = capfd.readouterr().err
    assert "never retrieved" not in err
    assert "a callback ended while the stack was stopping: RuntimeError: cannot use Destroyable" in err
    assert "test_stack_stop.py" in err and "_raise_in_a_callback" in err


def test_an_executor_without_futures_is_fine():
    Stack._report_unretrieved_callback_errors(types.SimpleNamespace(executor=object()))  # type: ignore[arg-type]
