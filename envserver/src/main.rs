use mujoco_rs::prelude::*;
fn main(){ let m = MjModel::from_xml_string("<mujoco><worldbody><body><freejoint/><geom size='.1'/></body></worldbody></mujoco>").unwrap(); let _d = MjData::new(&m); }
