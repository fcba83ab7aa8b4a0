"""The live half of the agent: inference, lane fitting, publishing, the dashboard (docs/architecture.md, stages 7-8)."""
