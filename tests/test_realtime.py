"""realtime: the loop/background CPU split ($HIL_LOOP_CPU), the device-IRQ report, the
PM QoS wake-up latency request ($HIL_CPU_DMA_LATENCY_US) and the kernel's network drop
counters the real-time benchmark reads."""
from __future__ import annotations

import os

import pytest

from realtime import (LATENCY_ENV, LOOP_CPU_ENV, background_cpu, cpu_dma_latency_request_us, halting_idle_latency_us,
                      irq_report, loop_cpu)
from realtime.netns import kernel_net_counters, kernel_net_delta, softnet_counters, udp_counters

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


def _cpuidle(root, states):
    for cpu, per_cpu in states.items():
        for i, (name, lat) in enumerate(per_cpu):
            d = root / f"cpu{cpu}" / "cpuidle" / f"state{i}"
            d.mkdir(parents=True)
            (d / "name").write_text(name + "\n")
            (d / "latency").write_text(f"{lat}\n")


def test_the_latency_request_keeps_the_shallowest_halting_state_never_poll_only(tmp_path, monkeypatch):
    """0 us would allow only polling idle, which a hypervisor sees as a busy vCPU (it then
    took each vCPU away for 100 ms slices here): the request is the shallowest halting
    state's exit latency, over all CPUs, POLL ignored."""
    monkeypatch.delenv(LATENCY_ENV, raising=False)
    kvm = tmp_path / "kvm"
    _cpuidle(kvm, {0: [("POLL", 0), ("haltpoll", 1)], 1: [("POLL", 0), ("haltpoll", 1)]})
    assert halting_idle_latency_us(str(kvm)) == 1
    assert cpu_dma_latency_request_us(str(kvm)) == (1, "the shallowest halting idle state")
    metal = tmp_path / "metal"
    _cpuidle(metal, {0: [("POLL", 0), ("C1", 2), ("C1E", 10), ("C6", 133)], 1: [("POLL", 0), ("C6", 133)]})
    assert cpu_dma_latency_request_us(str(metal))[0] == 2
    none = tmp_path / "none"
    none.mkdir()
    assert halting_idle_latency_us(str(none)) is None
    assert cpu_dma_latency_request_us(str(none)) == (0, "no cpuidle states listed")
    _cpuidle(tmp_path / "pollonly", {0: [("POLL", 0)]})
    assert halting_idle_latency_us(str(tmp_path / "pollonly")) is None


def test_the_latency_request_env_overrides_and_refuses_what_is_not_microseconds(tmp_path, monkeypatch):
    kvm = tmp_path / "kvm"
    _cpuidle(kvm, {0: [("POLL", 0), ("haltpoll", 1)]})
    monkeypatch.setenv(LATENCY_ENV, "0")
    assert cpu_dma_latency_request_us(str(kvm)) == (0, f"${LATENCY_ENV}")
    for bad in ("-3", "1.5", "fast"):
        monkeypatch.setenv(LATENCY_ENV, bad)
        with pytest.raises(ValueError, match=rf"\${LATENCY_ENV}=.*expected a whole number of microseconds >= 0"):
            cpu_dma_latency_request_us(str(kvm))


SNMP = """Ip: Forwarding DefaultTTL
Ip: 1 64
Udp: InDatagrams NoPorts InErrors OutDatagrams RcvbufErrors SndbufErrors InCsumErrors IgnoredMulti MemErrors
Udp: 1397 0 3 1342 2 1 0 0 0
UdpLite: InDatagrams NoPorts InErrors OutDatagrams RcvbufErrors SndbufErrors InCsumErrors IgnoredMulti MemErrors
UdpLite: 0 0 0 0 0 0 0 0 0
"""


def test_kernel_net_counters_read_udp_drops_and_softnet_per_cpu_summed():
    udp = udp_counters(SNMP)
    assert (udp["InErrors"], udp["RcvbufErrors"], udp["SndbufErrors"], udp["OutDatagrams"]) == (3, 2, 1, 1342)
    soft = softnet_counters("013835b5 00000002 0000000b 00000000\n01171955 00000001 00000013 00000000\n")
    assert soft == {"dropped": 3, "time_squeeze": 0x0B + 0x13}
    with pytest.raises(ValueError, match="expected one 'Udp:' header"):
        udp_counters("Ip: Forwarding\nIp: 1\n")
    with pytest.raises(ValueError, match=r"softnet_stat line 2: expected at least 3 hexadecimal columns"):
        softnet_counters("0 0 0\nzz 1\n")
    now = kernel_net_counters()  # this machine's /proc, read as the benchmark reads it
    assert set(now) == {"udp_InErrors", "udp_RcvbufErrors", "udp_SndbufErrors", "udp_MemErrors",
                        "softnet_dropped", "softnet_time_squeeze"} and all(v >= 0 for v in now.values())
    later = dict(now, udp_RcvbufErrors=now["udp_RcvbufErrors"] + 4)
    assert kernel_net_delta(now, later) == dict.fromkeys(now, 0) | {"udp_RcvbufErrors": 4}
