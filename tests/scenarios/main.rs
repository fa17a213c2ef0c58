//! mage's end-to-end scenarios: the whole stack against the simulator, under paused time,
//! compiled into one test binary (fast to build). Each module says what it covers;
//! shared fixtures live in `support`.

mod building;
mod determinism;
mod fleet;
mod kidnap;
mod landmarks;
mod layers;
mod maps;
mod operator;
mod people;
mod slam;
mod support;
mod wander;
