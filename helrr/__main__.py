from helrr.cli import main

raise SystemExit(main())
