from aerotwin.cli import main

raise SystemExit(main())
