"""``python -m builders.clipfind VIDEO_OR_LIST --out clips.csv`` (see :func:`builders.clipfind.main`)."""

from . import main

raise SystemExit(main())
