-- Contacts by kind and fault, and what the safety layer did, per evaluated
-- episode (NULL for episodes recorded before either was measured).
ALTER TABLE eval_episodes ADD COLUMN contacts_walker BIGINT;
ALTER TABLE eval_episodes ADD COLUMN contacts_wheelchair BIGINT;
ALTER TABLE eval_episodes ADD COLUMN contacts_static BIGINT;
ALTER TABLE eval_episodes ADD COLUMN at_fault_contacts BIGINT;
ALTER TABLE eval_episodes ADD COLUMN at_fault_people BIGINT;
ALTER TABLE eval_episodes ADD COLUMN shield_commands BIGINT;
ALTER TABLE eval_episodes ADD COLUMN shield_shielded BIGINT;
ALTER TABLE eval_episodes ADD COLUMN shield_brakes BIGINT;
ALTER TABLE eval_episodes ADD COLUMN shield_steps BIGINT;
