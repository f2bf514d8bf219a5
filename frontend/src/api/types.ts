/** Short names for the API's schemas (generated in schema.d.ts). */
import type { Schemas } from "./client";

export type User = Schemas["UserPublic"];
export type Role = User["role"];
export type Subject = Schemas["SubjectPublic"];
export type SubjectCreate = Schemas["SubjectCreate"];
export type SubjectUpdate = Schemas["SubjectUpdate"];
export type Session = Schemas["SessionPublic"];
export type SessionCreate = Schemas["SessionCreate"];
export type SessionSummary = Schemas["SessionSummaryPublic"];
export type FPVCParams = Schemas["FPVCParams"];
export type TrajectorySpec = Schemas["TrajectorySpec"];
export type ProgramSpec = Schemas["ProgramSpec"];
export type Robot = Schemas["RobotPublic"];
export type RobotLink = Schemas["RobotLinkPublic"];
export type ParameterChange = Schemas["ParameterChangePublic"];
export type SafetyEvent = Schemas["SafetyEventPublic"];
export type Questionnaire = Schemas["QuestionnairePublic"];
export type Feeling = Schemas["QuestionnairePublic"]["feeling"];
export type TelemetryWindow = Schemas["TelemetryWindowPublic"];
export type CareTeam = Schemas["CareTeamPublic"];
export type AuditEvent = Schemas["AuditEventPublic"];
export type SegmentSpec = Schemas["SegmentSpec"];
export type ProgramTemplate = Schemas["ProgramTemplatePublic"];
export type ProgramTemplateCreate = Schemas["ProgramTemplateCreate"];
