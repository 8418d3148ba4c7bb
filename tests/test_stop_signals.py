"""SIGTERM stops a run as Ctrl-C does; a run whose SIGINT is ignored says how to stop it (in fresh interpreters:
signal handlers belong to the main thread of the process that runs them)."""
import signal
import subprocess
import sys
import textwrap

SNIPPET = textwrap.dedent("""
    import os, signal, time
    from torchrl_mpc.trainers import StopRequested, stop_on_sigterm
    try:
        with stop_on_sigterm("probe"):
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(5)  # the handler raises here, in the main thread
        print("not stopped")
    except KeyboardInterrupt as err:  # Ctrl-C's path
        print("stopped:", type(err).__name__, isinstance(err, StopRequested), err)
    print("restored:", signal.getsignal(signal.SIGTERM) is signal.SIG_DFL)
""")


def run(snippet, sigint=signal.SIG_DFL):
    return subprocess.run([sys.executable, "-c", snippet], capture_output=True, text=True, timeout=300,
                          preexec_fn=lambda: signal.signal(signal.SIGINT, sigint))


def test_sigterm_raises_stop_requested_in_the_block_and_the_default_comes_back():
    proc = run(SNIPPET)
    assert proc.returncode == 0, proc.stderr
    assert proc.stdout.splitlines() == ["stopped: StopRequested True SIGTERM received", "restored: True"]
    assert "SIGINT is ignored" not in proc.stderr


def test_a_second_sigterm_ends_the_process_at_once():
    proc = run("import signal, os\n" + textwrap.dedent("""
        from torchrl_mpc.trainers import stop_on_sigterm
        with stop_on_sigterm("probe"):
            try:
                os.kill(os.getpid(), signal.SIGTERM)
            except KeyboardInterrupt:
                os.kill(os.getpid(), signal.SIGTERM)  # while the first stop is being handled
                import time; time.sleep(5)
        print("survived")
    """))
    assert proc.returncode == -signal.SIGTERM and "survived" not in proc.stdout, (proc.returncode, proc.stdout)


def test_a_handler_installed_by_someone_else_is_kept():
    proc = run(textwrap.dedent("""
        import signal
        from torchrl_mpc.trainers import stop_on_sigterm
        mine = lambda *a: None
        signal.signal(signal.SIGTERM, mine)
        with stop_on_sigterm("probe"):
            inside = signal.getsignal(signal.SIGTERM) is mine
        print(inside, signal.getsignal(signal.SIGTERM) is mine)
    """))
    assert proc.stdout.split() == ["True", "True"], proc.stderr


def test_an_ignored_sigint_is_reported_with_the_way_to_stop():
    proc = run(SNIPPET, sigint=signal.SIG_IGN)  # as a shell's `cmd &` starts it
    assert proc.returncode == 0, proc.stderr
    assert "probe: SIGINT is ignored in this process" in proc.stderr and "(SIGTERM) stops it" in proc.stderr
    assert "stopped: StopRequested True" in proc.stdout


def test_an_interrupt_hidden_behind_a_clean_up_error_is_still_an_interrupt():
    # A Ctrl-C while TorchRL starts its workers surfaces as the RuntimeError of its clean-up.
    from torchrl_mpc.trainers.stop_signals import interrupted

    def failing_clean_up():
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt:
            raise RuntimeError("Converting a tensordict to boolean value is not permitted")  # noqa: B904 - as TorchRL does

    try:
        failing_clean_up()
    except RuntimeError as err:
        hidden = err
    assert interrupted(hidden) and interrupted(KeyboardInterrupt()) and interrupted(StopIteration()) is False
    try:
        raise ValueError("a plant could not be built") from OSError("no display")
    except ValueError as err:
        assert not interrupted(err)


def test_after_disarming_a_sigterm_ends_the_process_at_once():
    # A stop has begun (Ctrl-C, an error): a service manager's SIGTERM must not interrupt it with a second request.
    proc = run(textwrap.dedent("""
        import os, signal, time
        from torchrl_mpc.trainers import disarm_sigterm, stop_on_sigterm
        with stop_on_sigterm("probe"):
            try:
                raise KeyboardInterrupt  # Ctrl-C
            except KeyboardInterrupt:
                disarm_sigterm()
                os.kill(os.getpid(), signal.SIGTERM)
                time.sleep(5)
        print("survived")
    """))
    assert proc.returncode == -signal.SIGTERM and "survived" not in proc.stdout, (proc.returncode, proc.stdout)
