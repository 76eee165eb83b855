"""What every benchmark prints with its figures: the machine it ran on."""
import os
import platform


def machine() -> dict:
    """CPU model, core count, 1-minute load average and Python version."""
    cpu = platform.processor() or ''
    try:
        with open('/proc/cpuinfo') as f:
            for line in f:
                if line.startswith('model name'):
                    cpu = line.split(':', 1)[1].strip()
                    break
    except OSError:
        pass
    try:
        load = os.getloadavg()[0]
    except OSError:
        load = float('nan')
    return {'cpu': cpu, 'cores': os.cpu_count(), 'loadavg_1min': round(load, 2),
            'python': platform.python_version()}
