"""Finding a launcher's child processes through /proc, for the process tests."""

from pathlib import Path


def children_of(pid: int) -> dict[int, str]:
    """Processes started with `--parent <pid>` (every child of that launcher)."""
    found = {}
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            argv = (d / "cmdline").read_bytes().split(b"\0")
            state = (d / "stat").read_text().split(") ")[-1].split()[0]
        except OSError:
            continue
        if b"--parent" in argv and argv[argv.index(b"--parent") + 1:][:1] == [str(pid).encode()]:
            if state != "Z":  # a zombie is already dead, its parent just has not reaped it
                found[int(d.name)] = b" ".join(argv).decode()
    return found
