"""`sqs convert-mcap`, `sqs export-mcap`, `sqs export-weights` and `sqs weights-info`: files for other tools
(Foxglove, mmdetection) and what a checkpoint file holds."""


def add_parsers(verbs) -> None:
    p = verbs.add_parser("convert-mcap", help="nuScenes-layout dataset -> one MCAP per scene",
                         description="Write each scene's keyframes as an MCAP file in the layout of foxglove's "
                                     "nuScenes converter (protobuf foxglove.* messages), plus splits.json.")
    p.add_argument("--source", required=True, help="nuScenes-layout dataset root (real or `sqs synth`)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--version", default=None, help="table folder, e.g. v1.0-mini (default: the only one)")
    p.add_argument("--sweeps", action="store_true",
                   help="also write every camera frame between keyframes (the sweeps/ files), for ingest --sweeps")
    p.set_defaults(func=cmd_convert_mcap)

    p = verbs.add_parser("export-mcap", help="a stage's results -> one MCAP for Foxglove",
                         description="Write what a stage folder holds (now: an ingest output's images, LiDAR "
                                     "depth, boxes, occupancy and frames) as one MCAP file, scene after scene.")
    p.add_argument("stage_dir", metavar="RUN_STAGE_DIR", help="<run root>/<stage>/<key>/, or an ingest --out folder")
    p.add_argument("--out", required=True, metavar="FILE.mcap", help="output file")
    p.set_defaults(func=cmd_export_mcap)

    p = verbs.add_parser("export-weights", help="pre-trained backbone + FPN -> an mmdetection checkpoint",
                         description="Write a pretrain stage's image backbone and FPN as an mmdetection checkpoint "
                                     "({'meta', 'state_dict'} with backbone.* / neck.* under mmdet's ResNet and FPN "
                                     "names), for GaussianFormer's or SparseBEV's load_from.")
    p.add_argument("pretrain_dir", metavar="PRETRAIN_DIR", help="<run root>/pretrain/<key>/ (model.pt, config.json)")
    p.add_argument("--out", required=True, metavar="FILE.pth", help="output file")
    p.add_argument("--key-prefix", default="", choices=("", "img_"),
                   help="'' (default): backbone.* / neck.*, a detector's keys; 'img_': img_backbone.* / img_neck.*, "
                        "GaussianFormer's and SparseBEV's model keys for a plain load_from")
    p.set_defaults(func=cmd_export_weights)

    p = verbs.add_parser("weights-info", help="what a checkpoint file's keys are (for backbone_weights)",
                         description="List a checkpoint's top-level key prefixes with their key and value counts, "
                                     "the backbone_key_prefix its layout needs, its DCN offset stages and any "
                                     "legacy conv2_offset keys (checkpoints/README.md).")
    p.add_argument("file", metavar="FILE", help="a .pth file (loaded with weights_only=True)")
    p.add_argument("--keys", action="store_true", help="also print every key with its shape")
    p.set_defaults(func=cmd_weights_info)


def cmd_convert_mcap(args, stages=None) -> int:
    from sqs.data.mcap_convert import convert_dataset

    summary = convert_dataset(args.source, args.out, version=args.version, sweeps=args.sweeps)
    print(f"convert-mcap: {summary['keyframes']} keyframes in {summary['recordings']} recordings in "
          f"{summary['seconds']:.1f} s -> {args.out} ({', '.join(summary['messages'])})")
    return 0


def cmd_export_mcap(args, stages=None) -> int:
    from sqs.data.mcap_export import export_mcap

    summary = export_mcap(args.stage_dir, args.out)
    topics = len(summary["messages"])
    print(f"export-mcap: {summary['samples']} samples of {summary['scenes']} scenes, "
          f"{sum(summary['messages'].values())} messages on {topics} topics -> {args.out}")
    return 0


def cmd_export_weights(args, stages=None) -> int:
    from sqs.infer.export_weights import export_pretrained

    meta = export_pretrained(args.pretrain_dir, args.out, args.key_prefix)
    b, n = meta["backbone"], meta["neck"]
    print(f"export-weights: ResNet-{b['depth']} ({b['style']}, DCN {b['stage_with_dcn']}) + FPN "
          f"{n['out_channels']} x {n['num_outs']} levels -> {args.out}")
    return 0


def cmd_weights_info(args, stages=None) -> int:
    from sqs.model.backbone_weights import describe_keys, read_state_dict

    state, _ = read_state_dict(args.file, "weights-info")
    print(f"{args.file}: {len(state)} tensors")
    print(describe_keys(state))
    if args.keys:
        for key, value in state.items():
            print(f"  {key} {tuple(value.shape)}")
    return 0
