"""companion demo: the README's main command.

v1 (this file): the scripted demo -- render a short hard flight over the procedural terrain,
replay it with our VO and the OpenCV baseline, print the metrics side by side and write out/demo
(see companion.demo_scripted). The SITL closed loop will become the default and this stays as
``companion demo --scripted``.
"""
from __future__ import annotations


def add_arguments(p):
    from companion.demo_scripted import add_arguments as scripted_arguments
    p.add_argument("--scripted", action="store_true",
                   help="the scripted demo (render + replay); currently the only mode")
    scripted_arguments(p)


def run(args) -> int:
    from companion.demo_scripted import run_scripted_demo
    return run_scripted_demo(args)
