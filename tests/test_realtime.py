"""realtime: the loop/background CPU split ($HIL_LOOP_CPU) and the device-IRQ report."""
from __future__ import annotations

import os

import pytest

from realtime import LOOP_CPU_ENV, background_cpu, irq_report, loop_cpu

CPUS = sorted(os.sched_getaffinity(0))


def test_loop_cpu_default_is_the_last_and_the_env_overrides(monkeypatch):
    monkeypatch.delenv(LOOP_CPU_ENV, raising=False)
    assert loop_cpu() == CPUS[-1]
    assert background_cpu() == (CPUS[0] if len(CPUS) > 1 else None)
    monkeypatch.setenv(LOOP_CPU_ENV, str(CPUS[0]))
    assert loop_cpu() == CPUS[0]
    assert background_cpu() == (CPUS[1] if len(CPUS) > 1 else None)
    for bad, msg in (("x", "expected a CPU number"), (str(max(CPUS) + 7), "not a CPU this process may use")):
        monkeypatch.setenv(LOOP_CPU_ENV, bad)
        with pytest.raises(ValueError, match=msg):
            loop_cpu()


def test_irq_report_names_the_device_irqs_a_cpu_serves(tmp_path):
    (tmp_path / "interrupts").write_text(
        "           CPU0       CPU1\n"
        " 36:          0     651896 PCI-MSIX-0000:00:02.0   1-edge      virtio1-req.0\n"
        " 41:       5089          0 PCI-MSIX-0000:00:04.0   1-edge      virtio3-rx\n"
        " 42:          0          0 PCI-MSIX-0000:00:04.0   2-edge      virtio3-tx\n"
        "LOC:    3653948    4370729   Local timer interrupts\n")
    for irq, eff in (("36", "1"), ("41", "0"), ("42", "0-1")):
        (tmp_path / "irq" / irq).mkdir(parents=True)
        (tmp_path / "irq" / irq / "effective_affinity_list").write_text(eff + "\n")
    r1 = irq_report(1, proc=str(tmp_path))
    assert "virtio1-req.0 (IRQ 36, 651896 so far)" in r1 and "virtio3" not in r1 and LOOP_CPU_ENV in r1
    r0 = irq_report(0, proc=str(tmp_path))
    assert "virtio3-rx (IRQ 41, 5089 so far)" in r0 and "virtio1" not in r0
    (tmp_path / "interrupts").write_text("           CPU0       CPU1\n")
    assert irq_report(1, proc=str(tmp_path)) == "device IRQs on CPU 1: none"
    assert "unknown" in irq_report(1, proc=str(tmp_path / "missing"))
