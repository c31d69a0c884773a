from safefilter.cli import main

raise SystemExit(main())
