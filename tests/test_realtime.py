"""Keeping Python's garbage collector out of the real-time loops (gaitlab.realtime)."""

from __future__ import annotations

import gc
import subprocess
import sys
import textwrap

from gaitlab.realtime import GcPauses


def test_a_frozen_heap_is_out_of_the_collectors_reach_and_new_garbage_is_still_collected():
    # In a process of its own: freezing this test process's heap would keep it for good.
    script = textwrap.dedent(
        """
        import gc
        from gaitlab.realtime import freeze_heap

        kept = [[i] for i in range(50_000)]  # long-lived objects, built before the loop
        frozen = freeze_heap()
        tracked = {id(o) for o in gc.get_objects()}
        assert frozen == gc.get_freeze_count() >= 50_000, frozen
        assert not any(id(o) in tracked for o in kept[:100])  # not walked by a collection

        class Node:
            pass

        def cycle():
            a, b = Node(), Node()
            a.other, b.other = b, a

        for _ in range(100):
            cycle()
        assert gc.collect() >= 200  # the collector still frees cycles made afterwards
        print("ok")
        """
    )
    done = subprocess.run(
        [sys.executable, "-c", script], capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "ok"


def test_gc_pauses_records_the_longest_collection_until_uninstalled():
    pauses = GcPauses().install()
    try:
        garbage = [[[] for _ in range(100)] for _ in range(1000)]
        del garbage
        gc.collect()
        first = pauses.longest
        assert first > 0.0
    finally:
        pauses.uninstall()
    gc.collect()
    assert pauses.longest == first  # no longer called
    pauses.uninstall()  # twice is harmless
