"""`semsafe scene`: write a procedural indoor scene (mesh, annotations, ground-truth splat)."""


def add_parser(sub):
    p = sub.add_parser('scene', help='generate a labelled procedural indoor scene',
                       description='Generate a procedural indoor scene (walls, doors, furniture, '
                                   'people, glass panels, clutter) and write scene.json, '
                                   'annotations.json (InteriorGS-style boxes), mesh.npz / mesh.ply '
                                   '(per-triangle class ids) and splat.ply (a ground-truth '
                                   'Gaussian map with class_id and kappa) to DIR.')
    p.add_argument('--seed', type=int, default=0, help='random seed (default 0)')
    p.add_argument('--kind', default='room', choices=['room', 'corridor', 'office', 'hall'],
                   help='scene layout (default room)')
    p.add_argument('--out', required=True, help='output directory (created)')
    p.add_argument('--splat-density', type=float, default=150.0,
                   help='ground-truth Gaussians per square metre of surface (default 150)')
    p.add_argument('--json', action='store_true', help='print one JSON object')
    p.set_defaults(func=run)
    return p


def run(args):
    import json
    from semsafe_ros.sim.scenes import make_scene
    scene = make_scene(args.kind, args.seed, splat_density=args.splat_density)
    paths = scene.save(args.out)
    summary = dict(scene.summary(), files=paths)
    if args.json:
        print(json.dumps(summary))
    else:
        for k in ('kind', 'seed', 'objects', 'object_counts', 'triangles', 'gaussians', 'start',
                  'goal'):
            print(f'{k:>14}: {summary[k]}')
        print(f'{"files":>14}: {args.out}/' + ', '.join(sorted(
            p.rsplit("/", 1)[-1] for p in paths.values())))
    return 0
