"""One farm range, rendered under bpy by the same path as `build.py render`:

    python -m nimbus.farm.worker [--remap MAP.json] -- SCENE.blend RENDER FLAGS...

MAP.json ({"job_dir": ..., "entries": [...]}, from assets.discover) points the .blend's
volumes and images at the task's local copies before the render starts."""
import json
import os
import sys


def main(argv):
    remap = None
    if argv[:1] == ["--remap"]:
        remap, argv = json.loads(open(argv[1]).read()), argv[2:]
    if argv[:1] == ["--"]:
        argv = argv[1:]
    from nimbus import cli

    args = cli.build_parser().parse_args(argv)

    def point_at_copies(scene):
        if remap:
            from nimbus.farm import assets
            assets.remap(remap["entries"], remap["job_dir"])

    return cli.render(args, after_open=point_at_copies)


if __name__ == "__main__":
    code = main(sys.argv[1:])
    if "nimbus.export.volumes" in sys.modules:  # os._exit skips atexit (as the CLI's own main)
        sys.modules["nimbus.export.volumes"].remove_temp_vdbs()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code or 0)
