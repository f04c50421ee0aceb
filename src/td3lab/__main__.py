from td3lab.cli import main

raise SystemExit(main())
