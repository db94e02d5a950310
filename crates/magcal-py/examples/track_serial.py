#!/usr/bin/env python3
"""Track the magnet from the array's serial port and print one fix per frame.

    python track_serial.py --port /dev/ttyUSB0 --bundle bundle.toml [--rig rig.toml]

The bytes are decoded by the core's decoder for the rig's [link] (v1 frames, or the text
lines a rig names), and each frame is located by the core's tracker, as `magcal track` does:
"no magnet" below the noise, warm starts from the last fix. Needs pyserial
(`pip install pyserial`). Ctrl-C stops.
"""

import argparse
import sys
import time

import serial  # pyserial

import magcal


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--port", required=True, help="serial port, e.g. /dev/ttyUSB0 or COM3")
    parser.add_argument("--bundle", required=True, help="the calibration bundle")
    parser.add_argument("--rig", help="the rig file (its [link] and rails); default built-in")
    parser.add_argument("--baud", type=int, help="baud rate (default: the rig's [link] baud)")
    parser.add_argument("--frames", type=int, help="stop after this many frames")
    parser.add_argument("--follow-no-magnet", action="store_true",
                        help="keep re-zeroing the offsets while no magnet is seen")
    args = parser.parse_args()

    rig = magcal.Rig.load(args.rig) if args.rig else None
    bundle = magcal.Bundle.load(args.bundle, rig=rig)
    decoder = magcal.FrameDecoder(rig)
    tracker = magcal.Tracker(bundle, follow_no_magnet=args.follow_no_magnet,
                             source_name=args.port)
    port = serial.Serial(args.port, args.baud or decoder.baud, timeout=0.1)
    start = time.monotonic()
    seen = 0
    try:
        while args.frames is None or seen < args.frames:
            data = port.read(port.in_waiting or 1)
            for frame in decoder.feed(data):
                try:
                    result = tracker.push(frame, t_s=time.monotonic() - start)
                except magcal.MagcalError as e:  # a frame of another array, say
                    print(f"frame {frame.seq}: {e}", file=sys.stderr)
                    continue
                seen += 1
                fix = result.fix
                if fix is None:
                    print(f"{result.seq:8d} {result.t_s:9.3f} s  {result.state}")
                else:
                    x, y, z = fix.position_m * 1e3
                    hx, hy, hz = fix.direction
                    print(f"{result.seq:8d} {result.t_s:9.3f} s  {result.state:13s} "
                          f"x {x:7.2f} y {y:7.2f} z {z:7.2f} mm  "
                          f"h ({hx:+.3f}, {hy:+.3f}, {hz:+.3f})  "
                          f"σ {fix.sigma_position_m.max() * 1e3:.2f} mm", flush=True)
                if args.frames is not None and seen >= args.frames:
                    break
    except KeyboardInterrupt:
        pass
    finally:
        port.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
