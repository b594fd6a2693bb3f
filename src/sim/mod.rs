//! The simulation: the road network, the demand of one episode, the time-stepped world, what it
//! measures, and scenarios (distributions of episodes).

pub mod batch;
pub mod city;
pub mod demand;
pub mod metrics;
pub mod scenario;
pub mod world;
