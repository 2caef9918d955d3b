"""`python -m agent_node --id 0 --team T --planner rigtree --connect tcp/127.0.0.1:7447`"""

from agent_node.node import main

raise SystemExit(main())
