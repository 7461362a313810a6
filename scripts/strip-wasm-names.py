#!/usr/bin/env python3
"""Drops the `name` custom section (the functions' symbol names, for stack
traces only) from wasm modules, in place; every other section is copied as
it is. rustc writes the section into release builds (1.1 MB of the worker's
module); `strip = true` would drop it too, but with it the `target_features`
section that wasm-bindgen reads.

    python3 scripts/strip-wasm-names.py MODULE.wasm...
"""
import sys


def uleb(b: bytes, i: int) -> tuple[int, int]:
    value = shift = 0
    while True:
        if i >= len(b):
            raise ValueError("truncated LEB128")
        x = b[i]
        i += 1
        value |= (x & 0x7F) << shift
        shift += 7
        if x < 0x80:
            return value, i


def strip(data: bytes) -> tuple[bytes, int]:
    """The module without its name section, and the bytes dropped."""
    if data[:4] != b"\0asm":
        raise ValueError("not a wasm module")
    out, i, dropped = [data[:8]], 8, 0
    while i < len(data):
        start = i
        sid = data[i]
        size, body = uleb(data, i + 1)
        end = body + size
        if end > len(data):
            raise ValueError(f"section at byte {start} runs past the end")
        if sid == 0:
            n, j = uleb(data, body)
            if data[j:j + n] == b"name":
                dropped += end - start
                i = end
                continue
        out.append(data[start:end])
        i = end
    return b"".join(out), dropped


def main() -> int:
    if len(sys.argv) < 2:
        print(__doc__.strip(), file=sys.stderr)
        return 2
    for path in sys.argv[1:]:
        with open(path, "rb") as f:
            data = f.read()
        try:
            new, dropped = strip(data)
        except ValueError as e:
            print(f"{path}: {e}", file=sys.stderr)
            return 1
        with open(path, "wb") as f:
            f.write(new)
        print(f"{path}: {len(data):,} -> {len(new):,} bytes (name section {dropped:,})", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
