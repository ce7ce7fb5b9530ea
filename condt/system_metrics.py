"""MLflow's system metrics (``system/cpu_utilization_percentage``, ``system/system_memory_usage_megabytes``,
disk, network, and ``system/gpu_*`` where a GPU and pynvml are present) for a trial's run.

MLflow's own monitor (`mlflow.system_metrics.system_metrics_monitor.SystemMetricsMonitor`)
samples in a thread of the trial's process and logs to the trial's run. It is driven through its
public methods only (start, collect/aggregate/publish, finish; its ``monitors`` and
``mlflow_logger``): tests/condt/test_tracking.py pins what this module relies on. It needs psutil; without
it system metrics are off, said once in the log. It samples every
``MLFLOW_SYSTEM_METRICS_SAMPLING_INTERVAL`` seconds (MLflow's variable; 5 s here unless set, as a
demo trial lasts a minute or two), and once more when the trial ends, so even a run shorter than
one interval has its point. A resumed attempt continues the steps of the attempts before it.
``MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING=false`` turns them off.
"""

from __future__ import annotations

import logging

from condt.settings import get_settings

log = logging.getLogger(__name__)
_said_off: list[bool] = []
_said_no_gpu: list[bool] = []


def _cuda() -> bool:
    try:
        import torch

        return torch.cuda.is_available()
    except Exception:
        return False


def enabled() -> bool:
    """Off where ``MLFLOW_ENABLE_SYSTEM_METRICS_LOGGING`` says false, or psutil is missing."""
    if not get_settings().system_metrics:
        return False
    try:
        import psutil  # noqa: F401  (MLflow's CPU, memory, disk and network monitors read it)
    except ImportError:
        if not _said_off:
            _said_off.append(True)
            log.warning("system metrics are off: psutil is not installed (pip install psutil)")
        return False
    return True


def _counting_monitor():
    """MLflow's monitor, counting the samples it publishes (a run shorter than one interval has
    none when it ends: `Monitor.stop` writes one then)."""
    from mlflow.system_metrics.system_metrics_monitor import SystemMetricsMonitor

    class CountingMonitor(SystemMetricsMonitor):
        published = 0

        def publish_metrics(self, metrics):
            super().publish_metrics(metrics)
            self.published += 1

    return CountingMonitor


def has_gpu_monitor(monitor) -> bool:
    """Whether MLflow's monitor samples a GPU (NVIDIA through nvidia-ml-py, or AMD's)."""
    from mlflow.system_metrics.metrics.gpu_monitor import GPUMonitor
    from mlflow.system_metrics.metrics.rocm_monitor import ROCMMonitor

    return any(isinstance(m, (GPUMonitor, ROCMMonitor)) for m in monitor.monitors)


class Monitor:
    """System metrics of one run while it trains: `start`, then `stop` before the run ends."""

    def __init__(self, run_id: str, tracking_uri: str) -> None:
        # its "started", "stopping", "terminated" and "skip GPU" lines, at INFO, on every trial
        logging.getLogger("mlflow.system_metrics").setLevel(logging.WARNING)
        interval = get_settings().system_metrics_interval_s
        self._monitor = _counting_monitor()(run_id, sampling_interval=interval, resume_logging=True,
                                            tracking_uri=tracking_uri)
        gpu = has_gpu_monitor(self._monitor)
        if not gpu and not _said_no_gpu and _cuda():
            _said_no_gpu.append(True)
            log.warning("GPU system metrics are off: this machine has a CUDA GPU but nvidia-ml-py "
                        "(pynvml) is not installed (pip install 'condt[gpu]', or nvidia-ml-py)")

    def start(self) -> None:
        self._monitor.start()

    def stop(self, wait: bool = True) -> None:
        """Stop sampling and write what is kept, plus a last sample if none was written yet;
        without `wait`, the monitor finishes in a thread of its own (for a run ended while MLflow
        is unreachable: its sampling thread may be waiting on MLflow)."""
        m = self._monitor
        if not wait:
            import threading

            threading.Thread(target=m.finish, name="system-metrics-finish", daemon=True).start()
            return
        try:
            m.finish()
            if not m.published:
                m.collect_metrics()
                m.publish_metrics(m.aggregate_metrics())
                m.mlflow_logger.flush()
        except Exception as exc:  # never the trial's failure: the metrics are a side view
            log.warning("could not write the run's system metrics (%s: %s)", type(exc).__name__,
                        str(exc)[:200])


def start(run_id: str, tracking_uri: str) -> Monitor | None:
    """A started monitor for `run_id`, or None where system metrics are off or cannot start."""
    if not enabled():
        return None
    try:
        monitor = Monitor(run_id, tracking_uri)
        monitor.start()
        return monitor
    except Exception as exc:
        log.warning("system metrics are off for run %s: %s: %s", run_id, type(exc).__name__,
                    str(exc)[:200])
        return None
