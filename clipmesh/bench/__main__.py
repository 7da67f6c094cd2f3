"""Command line of the benchmarks: ``python -m clipmesh.bench subdivision --json``."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m clipmesh.bench", description=__doc__)
    sub = parser.add_subparsers(dest="name", required=True)
    subdivision = sub.add_parser("subdivision", help="Loop limit-surface build and apply times")
    subdivision.add_argument("--json", action="store_true", help="print one JSON object")
    subdivision.add_argument("--repeats", type=int, default=30)
    subdivision.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    subdivision.add_argument(
        "--large-segments", type=int, default=250, help="size of the large case (250: ~50k verts)"
    )
    subdivision.add_argument("--device", default="cpu")
    raster = sub.add_parser("raster", help="renderer forward/backward time, peak memory")
    raster.add_argument("--json", action="store_true", help="print one JSON object")
    raster.add_argument("--views", type=int, default=25)
    raster.add_argument("--res", type=int, default=512, help="render resolution")
    raster.add_argument("--level", type=int, default=2, help="limit-surface level (2: 19k faces)")
    raster.add_argument("--map-res", type=int, default=512, help="albedo and normal map size")
    raster.add_argument("--vs-clip", metavar="MODEL", help="also time this open_clip encoder")
    raster.add_argument("--clip-res", type=int, default=224)
    raster.add_argument("--repeats", type=int, default=3)
    raster.add_argument("--device", default="cpu")
    iteration = sub.add_parser("iteration", help="one optimizer iteration against CLIP alone")
    iteration.add_argument("--json", action="store_true", help="print one JSON object")
    iteration.add_argument("--preset", default="draft")
    iteration.add_argument("--iterations", type=int, default=6)
    iteration.add_argument("--clip", default="ViT-B-32", help="open_clip model (random weights)")
    iteration.add_argument("--device", default="auto")
    iteration.add_argument(
        "--prior",
        metavar="random|NAME|FILE",
        help="with the diffusion prior term: 'random' (random weights of the published "
        "prior's shape: timing only), a published prior's name or a checkpoint file "
        "(default: no prior, whatever the preset)",
    )
    iteration.add_argument("--prior-steps", type=int, help="the prior's DDIM sampling steps")
    iteration.add_argument(
        "--nondeterministic",
        action="store_true",
        help="without torch's deterministic algorithms (Config.deterministic=False)",
    )
    fill = sub.add_parser("fill", help="the map fill (margin, seams) against a draft iteration")
    fill.add_argument("--json", action="store_true", help="print one JSON object")
    fill.add_argument("--repeats", type=int, default=5)
    fill.add_argument("--device", default="cpu")
    fill.add_argument(
        "--no-iteration", action="store_true", help="skip the draft iteration (slow on a CPU)"
    )
    prior = sub.add_parser("prior", help="diffusion-prior sampling: full against DDIM")
    prior.add_argument("--json", action="store_true", help="print one JSON object")
    prior.add_argument("--ddim-steps", type=int, default=50)
    prior.add_argument("--device", default="cpu")
    precision = sub.add_parser(
        "precision", help="CLIP's bfloat16 and float16 against float32 on the same renders"
    )
    precision.add_argument("--json", action="store_true", help="print one JSON object")
    precision.add_argument(
        "--clip", default="ViT-B-32", metavar="MODEL[:TAG]", help="open_clip model (no tag: random)"
    )
    precision.add_argument("--views", type=int, default=4)
    precision.add_argument("--res", type=int, default=224, help="render size before the resize")
    precision.add_argument("--device", default="cpu")
    quality = sub.add_parser(
        "quality", help="end-to-end generation judged on 12 shape-and-colour prompts (slow)"
    )
    quality.add_argument("--json", action="store_true", help="print one JSON object")
    quality.add_argument("--prompts", type=int, help="run only the first N prompts (of 12)")
    quality.add_argument(
        "--iterations", type=int, help="override the 600 iterations a run (a smoke test)"
    )
    quality.add_argument(
        "--references",
        type=Path,
        help="generate from each prompt's render in this file alone (tests/data/blender_*.npz)",
    )
    args = parser.parse_args(argv)

    if args.name == "quality":
        import logging

        from . import quality as bench_quality

        # Its progress lines on stderr; other loggers' (open_clip's model loading) only warnings.
        logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(message)s")
        bench_quality.log.setLevel(logging.INFO)
        result = bench_quality.run(args.prompts, args.iterations, args.references)
        if args.json:
            json.dump(result, sys.stdout)
            sys.stdout.write("\n")
        else:
            for row in result["prompts"]:
                sys.stdout.write(
                    f"{row['prompt']:>20}: judge {row['picked_caption']!r} "
                    f"(prompt ranked {row['prompt_caption_rank']}), "
                    f"closest {row['closest_shape']}\n"
                )
            n = result["n"]
            sys.stdout.write(
                f"caption {result['caption_right']}/{n}, shape {result['shape_right']}/{n}, "
                f"colour {result['colour_right']}/{n} in {result['seconds']:.0f} s\n"
            )
        return 0

    if args.name == "precision":
        from . import precision as bench_precision

        model, _, tag = args.clip.partition(":")
        result = bench_precision.run(model, tag or None, args.views, args.res, device=args.device)
        json.dump(result, sys.stdout)
        sys.stdout.write("\n")
        return 0

    if args.name == "prior":
        from . import prior as bench_prior

        json.dump(bench_prior.run(args.ddim_steps, device=args.device), sys.stdout)
        sys.stdout.write("\n")
        return 0
    if args.name == "fill":
        from . import fill as bench_fill

        result = bench_fill.run(args.repeats, args.device, iteration=not args.no_iteration)
        json.dump(result, sys.stdout)
        sys.stdout.write("\n")
        return 0
    if args.name == "iteration":
        from . import iteration as bench_iteration

        result = bench_iteration.run(
            args.preset,
            args.iterations,
            args.clip,
            args.device,
            deterministic=not args.nondeterministic,
            overrides={"prior_steps": args.prior_steps} if args.prior_steps else None,
            prior=args.prior,
        )
        json.dump(result, sys.stdout)
        sys.stdout.write("\n")
        return 0
    if args.name == "raster":
        from . import raster as bench_raster

        result = bench_raster.run(args.views, args.res, args.level, args.map_res, args.vs_clip,
                                  args.clip_res, args.repeats, args.device)  # fmt: skip
        json.dump(result, sys.stdout)
        sys.stdout.write("\n")
        return 0

    from . import subdivision as bench

    result = bench.run(args.repeats, args.threads, args.large_segments, args.device)
    if args.json:
        json.dump(result, sys.stdout)
        sys.stdout.write("\n")
    else:
        for row in result["results"]:
            sys.stdout.write(
                f"{row['case']:>10} level {row['level']}: {row['vertices']:>6} -> "
                f"{row['points']:>7} points, build {row['build_s']:.3f} s, "
                f"apply {row['apply_ms']:.3f} ms, +backward {row['apply_backward_ms']:.3f} ms\n"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
