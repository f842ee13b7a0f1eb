from buol.data.synthetic.cli import main

raise SystemExit(main())
