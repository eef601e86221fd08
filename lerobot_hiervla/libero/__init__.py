"""LIBERO helpers: offline set-up (`offline`), a scripted expert (`expert`), dataset recording
(`recorder`) and the `hiervla-demos` command (`demos_cli`). Nothing heavy is imported here."""
