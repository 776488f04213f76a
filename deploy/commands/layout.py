"""``wolfpack layout``: a grid layout and its exact optimum, or an arena room."""

from __future__ import annotations

import argparse


def add_layout(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "layout",
        help="show a grid layout and its exact optimum (or an arena with --arena)",
        description="Print a built-in layout (or a layout TOML file) and the "
        "exact minimum number of steps to deliver from its start. "
        "Without NAME, list the built-in layouts. With --arena: an arena room "
        "(world/arenas), its robots at the first test's start, 100 mm a character.",
    )
    p.add_argument("name", nargs="?", help="built-in layout name or path to a layout TOML")
    p.add_argument("--agents", type=int, default=2, help="number of agents (default 2)")
    p.add_argument("--arena", action="store_true", help="an arena room, not a grid layout")
    p.set_defaults(func=cmd_layout)


def cmd_layout(args: argparse.Namespace) -> int:
    from world.grid import GridTransport, builtin_layouts, load_layout, optimal_steps

    if args.arena:
        return _show_arena(args)
    if args.name is None:
        print("\n".join(builtin_layouts()))
        return 0
    layout = load_layout(args.name)
    env = GridTransport(layout, args.agents)
    env.reset()
    print(env.render_ansi(), end="")
    opt = optimal_steps(layout, args.agents)
    print(f"exact optimum from the start with {args.agents} agents: {opt} steps")
    return 0


def _show_arena(args: argparse.Namespace) -> int:
    from world.arena import Arena, builtin_arenas, load_arena

    if args.name is None:
        print("\n".join(builtin_arenas()))
        return 0
    layout = load_arena(args.name)
    env = Arena(layout, args.agents)
    tests = env.evaluation_starts().get("tests")
    env.reset(tests[0] if tests else None, episode=0)
    print(env.render_ansi(), end="")
    x0, x1, y0, y1 = layout.goal
    starts = ", ".join(layout.starts) or "random"
    print(f"room {layout.width:g} x {layout.height:g} mm; goal x {x0:g}-{x1:g}, y {y0:g}-{y1:g}; "
          f"{len(layout.obstacles)} obstacles; starts: {starts}")  # fmt: skip
    return 0
