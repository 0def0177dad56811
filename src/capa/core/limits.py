"""The bounds capa checks input against, in one place (options, JSONL lines, learner settings)."""

# The largest count or frame number stored: float64 (the detectors' arithmetic) holds every
# whole number up to it exactly, and two of them add up far below SQLite's int64 limit, past
# which SQLite would silently store a REAL.
MAX_COUNT = 2**53

SEED_MAX = 2**31 - 1  # seeds are stored in an INTEGER column, 32 bits on PostgreSQL
MAX_NOISE = 10.0  # sensor noise std in the ABA test; the readings themselves stay within a few units
MANY = 10**9  # a bound for counts of things (epochs, clips, keywords shown) that no run reaches


def available_memory() -> int | None:
    """Bytes of memory free for a new allocation (Linux's MemAvailable, else the physical
    total); None where neither can be read."""
    try:
        with open("/proc/meminfo", encoding="ascii") as handle:
            for line in handle:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    import os

    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None
