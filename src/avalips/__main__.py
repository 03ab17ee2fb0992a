from avalips.cli import main

raise SystemExit(main())
